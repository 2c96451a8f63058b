"""What a run records, streamed to disk as it goes, in bounded memory.

The emulator appends every frame it sends or receives and one plant-trace row per control
period to two spool files (``frames.spool``, ``trace.spool``), in blocks: whatever ends the
run (its end, a signal, a kill, a crash of the peer), the spools hold everything up to the
last block written. :func:`finalize` turns them into the run's log (python-can's writer for
the extension: BLF, ASC, MF4, ...) and ``trace.npz``, chunk by chunk, and removes them.

Spool formats (little endian): a frame is ``<d I B B 64s``: timestamp [s], CAN ID, payload
length, flags (bit 0: received, bit 1: FD, bit 2: extended ID), payload; the trace spool
starts with a line of column names and holds float64 rows.
"""

from __future__ import annotations

import contextlib
import os
import struct
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from drive_hil.errors import HilError
from drive_hil.trace import write_npz

FRAMES_SPOOL = "frames.spool"
TRACE_SPOOL = "trace.spool"
TRACE_NPZ = "trace.npz"
_FRAME = struct.Struct("<dIBB64s")
FRAME_DTYPE = np.dtype([("ts", "<f8"), ("id", "<u4"), ("len", "u1"), ("flags", "u1"),
                        ("data", "V64")])
assert FRAME_DTYPE.itemsize == _FRAME.size
RX, FD, EXTENDED = 1, 2, 4
#: the logs' channel: python-can's 0, which BLF and ASC show as CAN 1 (CANoe's first channel)
LOG_CHANNEL = 0


class RecordError(HilError):
    """A record could not be written (a full disk, a missing folder): one clear line."""


def _io_error(path: Path, exc: OSError) -> RecordError:
    return RecordError(f"cannot write {path}: {exc.strerror or exc}")


class MemoryRecorder:
    """Frames and trace rows kept in lists: for in-process runs and tests."""

    def __init__(self, trace_names: tuple[str, ...]) -> None:
        self.trace_names = trace_names
        self.frames: list[tuple[float, int, bytes, bool]] = []
        self.rows: list[tuple[float, ...]] = []

    def frame(self, ts: float, can_id: int, data: bytes, is_rx: bool,
              extended: bool = False) -> None:
        self.frames.append((ts, can_id, data, is_rx))

    def row(self, values: tuple[float, ...]) -> None:
        self.rows.append(values)

    def rows_recorded(self) -> int:
        return len(self.rows)

    def trace(self) -> dict[str, np.ndarray]:
        arr = np.array(self.rows, dtype=np.float64).reshape(-1, len(self.trace_names))
        return {k: arr[:, i].copy() for i, k in enumerate(self.trace_names)}

    def flush(self) -> None:
        return None

    def close(self) -> None:
        return None


class StreamRecorder:
    """Frames and trace rows appended to the spool files of ``out`` in blocks of
    ``block`` records: memory stays constant whatever the run's length."""

    def __init__(self, out: Path, trace_names: tuple[str, ...], block: int = 512) -> None:
        self.out = out
        self.trace_names = trace_names
        self.block = block
        self._frames = bytearray()
        self._rows: list[float] = []
        self._n_frames = self._n_rows = 0
        self.frame_count = 0
        self.row_count = 0
        self.frames_path = out / FRAMES_SPOOL
        self.trace_path = out / TRACE_SPOOL
        #: the first write error: after it, records are dropped (the spools keep what fit)
        self.failed: RecordError | None = None
        try:
            self._ff = open(self.frames_path, "wb", buffering=0)  # noqa: SIM115 (kept open)
            self._tf = open(self.trace_path, "wb", buffering=0)  # noqa: SIM115
            self._tf.write((",".join(trace_names) + "\n").encode())
        except OSError as exc:
            raise _io_error(out, exc) from exc

    def frame(self, ts: float, can_id: int, data: bytes, is_rx: bool,
              extended: bool = False) -> None:
        flags = (RX if is_rx else 0) | (EXTENDED if extended else 0)
        self._frames += _FRAME.pack(ts, can_id, len(data), flags, data)
        self._n_frames += 1
        if self._n_frames >= self.block:
            self._flush_frames()

    def rows_recorded(self) -> int:
        """Rows in the spool and in the block: what the trace will hold. Counted from the
        values themselves (one extend per row, which a signal cannot split), so that it is
        right whenever a signal stops the run."""
        return self.row_count + len(self._rows) // len(self.trace_names)

    def row(self, values: tuple[float, ...]) -> None:
        self._rows.extend(values)
        self._n_rows += 1
        if self._n_rows >= self.block:
            self._flush_rows()

    def mark_failed(self, error: RecordError) -> None:
        """A write of these spools failed elsewhere (the compiled engine's writer): drop
        what is buffered from now on."""
        self.failed = self.failed or error

    def _fail(self, path: Path, exc: OSError) -> RecordError:
        self.failed = self.failed or _io_error(path, exc)
        self._frames.clear()
        self._rows.clear()
        self._n_frames = self._n_rows = 0
        return self.failed

    def _flush_frames(self) -> None:
        if self.failed is not None:
            raise self.failed
        try:
            self._ff.write(self._frames)
        except OSError as exc:
            raise self._fail(self.frames_path, exc) from exc
        self.frame_count += self._n_frames
        self._frames.clear()
        self._n_frames = 0

    def _flush_rows(self) -> None:
        if self.failed is not None:
            raise self.failed
        try:
            self._tf.write(np.asarray(self._rows, dtype="<f8").tobytes())
        except OSError as exc:
            raise self._fail(self.trace_path, exc) from exc
        self.row_count += self._n_rows
        self._rows.clear()
        self._n_rows = 0

    def flush(self) -> None:
        """Writes the blocks (raises RecordError); after a write error, drops them."""
        if self.failed is not None:
            self._frames.clear()
            self._rows.clear()
            self._n_frames = self._n_rows = 0
            return
        if self._n_frames:
            self._flush_frames()
        if self._n_rows:
            self._flush_rows()

    def close(self) -> None:
        try:
            self.flush()
        finally:
            self._ff.close()
            self._tf.close()


class Reserve:
    """Room held on the output's disk for a process's last words: ``nbytes`` written at the
    start (a disk already full fails here, before the run) and freed by :meth:`release`, just
    before the results are written, so that a disk that fills during the run still takes
    them."""

    def __init__(self, out: Path, role: str, nbytes: int) -> None:
        self.path = out / f".reserve-{role}"
        try:
            with open(self.path, "wb") as f:
                f.write(bytes(nbytes))
                f.flush()
                os.fsync(f.fileno())
        except OSError as exc:
            with contextlib.suppress(OSError):
                self.path.unlink()
            raise _io_error(self.path.parent, exc) from exc

    def release(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    def __enter__(self) -> Reserve:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def has_spools(out: Path) -> bool:
    return (out / FRAMES_SPOOL).exists() or (out / TRACE_SPOOL).exists()


def finalize(out: Path, log_file: str, channel: int | str = LOG_CHANNEL,
             chunk: int = 1 << 16,
             derived: Mapping[str, Callable[[np.ndarray], np.ndarray]] | None = None) -> int:
    """Turn the spools of ``out`` into ``log_file`` and ``trace.npz`` and remove them; returns
    the frames written. Chunks of ``chunk`` frames are sorted by time with a carry of the last
    second, so memory stays bounded and frames a node recorded slightly out of order (kernel
    receive timestamps) still come out in order."""
    n = 0
    fpath = out / FRAMES_SPOOL
    if fpath.exists():
        size = fpath.stat().st_size // FRAME_DTYPE.itemsize
        import can  # python-can's log writers: only in the process that writes the log

        try:
            # read, not mapped: mapped pages would stay in this process's resident set
            with open(fpath, "rb") as spool, can.Logger(str(out / log_file)) as logger:
                carry = np.empty(0, dtype=FRAME_DTYPE)
                for start in range(0, size, chunk):
                    got = np.fromfile(spool, dtype=FRAME_DTYPE, count=min(chunk, size - start))
                    block = np.concatenate([carry, got])
                    block = block[np.argsort(block["ts"], kind="stable")]
                    last = start + chunk >= size
                    cut = len(block) if last else int(np.searchsorted(
                        block["ts"], block["ts"][-1] - 1.0, side="right"))
                    n += _log_rows(logger, block[:cut], channel)
                    carry = block[cut:]
                n += _log_rows(logger, carry, channel)
        except OSError as exc:
            # a log cut short can look whole (the writer closes it with a valid footer): it
            # goes, and the spool, which holds every frame, stays
            with contextlib.suppress(OSError):
                (out / log_file).unlink()
            raise RecordError(f"cannot write {out / log_file}: {exc.strerror or exc}; the "
                              f"partial log was removed, its frames stay in {fpath}") from exc
        fpath.unlink()
    tpath = out / TRACE_SPOOL
    if tpath.exists():
        try:
            write_npz(tpath, out / TRACE_NPZ, derived=derived)
        except OSError as exc:
            with contextlib.suppress(OSError):
                (out / TRACE_NPZ).unlink()
            raise RecordError(f"cannot write {out / TRACE_NPZ}: {exc.strerror or exc}; the "
                              f"partial file was removed, the trace stays in {tpath}") from exc
        tpath.unlink()
    return n


def _log_rows(logger: Any, rows: np.ndarray, channel: int | str) -> int:
    import can

    for r in rows:
        n = int(r["len"])
        fd = bool(r["flags"] & FD) or n > 8
        logger.on_message_received(can.Message(
            timestamp=float(r["ts"]), arbitration_id=int(r["id"]), data=bytes(r["data"])[:n],
            is_extended_id=bool(r["flags"] & EXTENDED), is_rx=bool(r["flags"] & RX),
            channel=channel, is_fd=fd,
            bitrate_switch=fd))
    return len(rows)


def remove_outputs(out: Path, names: tuple[str, ...]) -> None:
    """Files of an earlier run in ``out`` go before a new run writes its own."""
    for name in names:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(out / name)
