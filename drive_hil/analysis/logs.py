"""Read any python-can log (BLF, ASC, candump -L .log, CSV, MF4, TRC) into flat arrays."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from drive_hil.errors import ConfigError


@dataclass
class FrameArrays:
    t: np.ndarray  # float64 seconds
    id: np.ndarray  # int64
    extended: np.ndarray  # bool
    fd: np.ndarray  # bool
    brs: np.ndarray  # bool
    dlc: np.ndarray  # int64 payload length in bytes
    data: np.ndarray  # (N, 64) uint8, zero padded
    special: np.ndarray  # bool: error or remote frame
    #: why the file looks cut short (a BLF holding fewer bytes than its header says), or None
    truncated: str | None = None

    def __len__(self) -> int:
        return int(self.t.shape[0])


def read_log(path: str | Path) -> FrameArrays:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"log file not found: {p}")
    t, ids, ext, fd, brs, dlc, special = [], [], [], [], [], [], []
    payload = bytearray()
    try:
        reader = can.LogReader(str(p))
    except (ValueError, ImportError, OSError) as exc:
        raise ConfigError(f"cannot read {p}: {exc}") from exc
    except Exception as exc:  # a corrupt header (BLF: struct.error, zlib.error, ...)
        raise ConfigError(f"cannot parse {p} as a CAN log: {exc or type(exc).__name__}") from exc
    try:
        for m in reader:
            t.append(m.timestamp)
            ids.append(m.arbitration_id)
            ext.append(m.is_extended_id)
            fd.append(m.is_fd)
            brs.append(m.bitrate_switch)
            n = len(m.data)
            dlc.append(n)
            special.append(m.is_error_frame or m.is_remote_frame)
            payload += bytes(m.data) + bytes(64 - n)
    except Exception as exc:  # a truncated or foreign file: one clear line, with a reason
        raise ConfigError(f"cannot parse {p} as a CAN log: "
                          f"{str(exc).strip() or type(exc).__name__ + ' (the reader says no more)'}"
                          ) from exc
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()
    n = len(t)
    truncated = _blf_cut_short(reader, p, n)
    return FrameArrays(
        t=np.asarray(t, dtype=np.float64), id=np.asarray(ids, dtype=np.int64),
        extended=np.asarray(ext, dtype=bool), fd=np.asarray(fd, dtype=bool),
        brs=np.asarray(brs, dtype=bool), dlc=np.asarray(dlc, dtype=np.int64),
        data=np.frombuffer(bytes(payload), dtype=np.uint8).reshape(n, 64),
        special=np.asarray(special, dtype=bool), truncated=truncated,
    )


def _blf_cut_short(reader: Any, path: Path, frames: int) -> str | None:
    """A BLF's header gives its size and object count when it was closed: a file that is
    shorter was cut (a copy broken off, a full disk), and reads as a valid, shorter log."""
    size = getattr(reader, "file_size", None)
    if not isinstance(reader, can.BLFReader) or not size:
        return None
    actual = path.stat().st_size
    if actual >= size:
        return None
    return (f"{path} is cut short: its header says {size} bytes and "
            f"{getattr(reader, 'object_count', '?')} objects, the file has {actual} bytes; "
            f"read {frames} frames, up to {100 * actual / size:.0f} % of it")
