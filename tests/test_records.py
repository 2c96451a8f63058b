"""The run's log as other tools read it: python-can channel 0 (CAN 1 in CANoe's numbering),
extended IDs kept extended."""

from __future__ import annotations

from pathlib import Path

import can
import pytest

from drive_hil.records import StreamRecorder, finalize


@pytest.mark.parametrize("suffix", ["blf", "asc"])
def test_logs_are_on_channel_0_and_keep_extended_ids(tmp_path: Path, suffix: str) -> None:
    rec = StreamRecorder(tmp_path, ("t", "x"))
    rec.frame(1.0, 0x200, b"\x01" * 8, False)
    rec.frame(1.1, 0x1ABCDE0, b"\x02" * 8, True, extended=True)
    rec.frame(1.2, 0x100, b"\x03" * 8, True)
    rec.row((0.0, 1.0))
    rec.close()
    assert finalize(tmp_path, f"frames.{suffix}") == 3
    with can.LogReader(str(tmp_path / f"frames.{suffix}")) as reader:
        msgs = list(reader)
    assert [m.arbitration_id for m in msgs] == [0x200, 0x1ABCDE0, 0x100]
    assert [m.is_extended_id for m in msgs] == [False, True, False]
    assert {m.channel for m in msgs} == {0}
    assert [m.is_rx for m in msgs] == [False, True, True]
