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


def test_a_disk_that_fills_while_the_log_is_written_leaves_no_log_that_looks_whole(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import errno

    from drive_hil.records import FRAMES_SPOOL, RecordError

    rec = StreamRecorder(tmp_path, ("t", "x"))
    for i in range(2000):
        rec.frame(i * 1e-3, 0x200, i.to_bytes(8, "little"), False)
    rec.close()
    written = [0]
    real = can.BLFWriter.on_message_received

    def fill_up(self, msg):  # type: ignore[no-untyped-def]
        written[0] += 1
        if written[0] > 500:  # the disk is full from here on
            raise OSError(errno.ENOSPC, "No space left on device")
        real(self, msg)

    monkeypatch.setattr(can.BLFWriter, "on_message_received", fill_up)
    with pytest.raises(RecordError) as err:
        finalize(tmp_path, "frames.blf")
    line = str(err.value)
    assert "frames.blf: No space left on device" in line and "\n" not in line
    assert "partial log was removed" in line
    assert not (tmp_path / "frames.blf").exists()  # nothing that reads as a whole log
    assert (tmp_path / FRAMES_SPOOL).stat().st_size > 0  # every frame is still there
