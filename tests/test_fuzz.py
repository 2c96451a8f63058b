"""Property-based fuzzing: no frame, however malformed, makes a decoder, the E2E checker or
a node raise, hang or send a command it should not."""

from __future__ import annotations

from typing import Any

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drive_hil import motors
from drive_hil.scenario import load_scenario
from drive_hil.wire.e2e import E2EReceiver, E2EStatus
from drive_hil.wire.frames import frame_of
from drive_hil.wire.protocol import Protocol

P = Protocol(0)
IDS = sorted({*P.by_id, 0x000, 0x7FF, 0x101, 0x201, 0x555})
frames = st.builds(
    lambda fid, data, ext, err, rtr: can.Message(arbitration_id=fid, data=data,
                                                 is_extended_id=ext, is_error_frame=err,
                                                 is_remote_frame=rtr and not err,
                                                 check=False),
    st.one_of(st.sampled_from(IDS), st.integers(0, 0x7FF)),
    st.binary(min_size=0, max_size=8), st.booleans(), st.booleans(), st.booleans())


@settings(max_examples=400)
@given(st.binary(min_size=0, max_size=64))
def test_every_codec_check_returns_a_reason_never_raises(data: bytes) -> None:
    for codec in [*P.codecs.values(), P.estimates]:
        reason, values = codec.check(data)
        assert (reason == "ok") == (values is not None)
        assert reason in ("ok", "wrong_length", "wrong_crc", "out_of_range")


@settings(max_examples=300)
@given(st.lists(st.tuples(st.integers(-5, 20), st.booleans()), max_size=100))
def test_e2e_checker_classifies_everything(seq: list[tuple[int, bool]]) -> None:
    r = E2EReceiver()
    for c, ok in seq:
        assert isinstance(r.check(c, ok), E2EStatus)
    assert sum(r.counts.values()) == len(seq)
    assert r.lost >= 0


@settings(max_examples=150, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frames, max_size=40))
def test_emulator_classifier_never_accepts_garbage(msgs: list[can.Message]) -> None:
    sc = load_scenario("scenarios/pmsm_seed.toml")
    bus = can.Bus(interface="virtual", channel="fuzz-e")
    try:
        node = motors.emulator_node(sc, bus)
        for m in msgs:
            values = node._classify(frame_of(m))
            if values is not None:  # only a frame with a valid CRC for the command ID
                assert m.arbitration_id == P.command.frame_id
                assert P.command.check(m.data)[0] == "ok"
    finally:
        bus.shutdown()


class ScriptedBus(can.BusABC):
    """Yields the given frames, then a FINISHED status; records what the node sends."""

    def __init__(self, msgs: list[can.Message]) -> None:
        super().__init__(channel="scripted")
        fin = P.status.pack(0, 3, 0, 1.0, 0, 0)
        self.queue = [*msgs, can.Message(arbitration_id=P.status.frame_id, data=fin,
                                         is_extended_id=False)]
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[Any, bool]:
        return (self.queue.pop(0) if self.queue else None), False


@settings(max_examples=150, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frames, max_size=40))
def test_controller_survives_garbage_and_never_drives_on_it(msgs: list[can.Message]) -> None:
    sc = load_scenario("scenarios/pmsm_seed.toml", ["run.peer_timeout_s=0.05"])
    bus = ScriptedBus(msgs)
    try:
        res = motors.controller_node(sc, bus).run()
    finally:
        bus.shutdown()
    assert res.exit_reason in ("finished", "peer_lost")
    for m in bus.sent:
        if m.arbitration_id == P.command.frame_id:
            values = P.command.unpack(m.data)
            # garbage can at most get a safe answer (outputs off), never an active command
            assert values[6] == 0
