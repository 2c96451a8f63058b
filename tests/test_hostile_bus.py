"""A hostile third node never changes a lockstep run: frames that fail E2E or length checks
are counted and ignored, replayed genuine frames are rejected by their counter and their
sample sequence, and the trace stays bit-identical to a clean run (classic and FD)."""

from __future__ import annotations

import functools
import time
from typing import Any

import can
import numpy as np
import pytest

from drive_hil.wire.protocol import Protocol

from .helpers import run_nodes

pytestmark = pytest.mark.slow  # closed-loop runs under a flood: not in -m quick

OVERRIDES = ["run.duration_s=0.1", "criteria.estimate_rel_error=inf"]
SCENARIOS = {"classic": "pmsm_seed", "fd": "pmsm_seed_fd"}


def intruder(kind: str, frame_format: str) -> Any:
    """A third node that hears each sensor frame and sends it again: with a spoiled CRC,
    one byte short, or as it was (a replay)."""
    p = Protocol(0, frame_format=frame_format)
    ids = {p.encoder.frame_id, p.currents.frame_id}

    def run(channel: str) -> None:
        bus = can.Bus(interface="virtual", channel=channel)
        sent, t_end = 0, time.monotonic() + 60
        try:
            while time.monotonic() < t_end:
                msg = bus.recv(0.5)
                if msg is None:
                    if sent:
                        return  # the run is over
                    continue
                if msg.arbitration_id not in ids:
                    continue
                data = bytearray(msg.data)
                if kind == "bad_crc":
                    data[0] ^= 0x5A
                elif kind == "bad_length":
                    data = data[:-1]
                bus.send(can.Message(arbitration_id=msg.arbitration_id, data=bytes(data),
                                     is_extended_id=False, is_fd=msg.is_fd,
                                     bitrate_switch=msg.bitrate_switch))
                sent += 1
        finally:
            bus.shutdown()
    return run


@functools.cache
def clean_trace(frame_format: str) -> dict[str, np.ndarray]:
    _, e, _ = run_nodes(SCENARIOS[frame_format], OVERRIDES, f"hostile-clean-{frame_format}")
    return {k: np.asarray(v) for k, v in e.trace.items()}


CASES = [(kind, counted, fmt) for fmt in ("classic", "fd")
         for kind, counted in (("bad_crc", ("wrong_crc",)), ("bad_length", ("wrong_length",)),
                               ("replay", ("e2e_sequence", "stale_sample", "unpaired")))]


@pytest.mark.parametrize(("kind", "counted", "frame_format"), CASES)
def test_a_flood_from_a_third_node_leaves_the_lockstep_trace_bit_identical(
        kind: str, counted: tuple[str, ...], frame_format: str) -> None:
    sc, e, c = run_nodes(SCENARIOS[frame_format], OVERRIDES, f"hostile-{kind}-{frame_format}",
                         intruder(kind, frame_format))
    assert e.exit_reason == "finished" and e.cycles == sc.cycles
    clean = clean_trace(frame_format)
    for name, column in clean.items():
        assert np.array_equal(np.asarray(e.trace[name]), column), name
    ctrl = c.summary()
    # the copies are counted (a few come after the controller's end, or before its start)
    assert sum(ctrl["rx_rejected"][r] for r in counted) >= 0.9 * sc.cycles
    assert ctrl["safe_answers"] == 0 and ctrl["samples"] == sc.cycles  # no extra law step
