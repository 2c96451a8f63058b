"""The plant trace read in bounded memory: chunks of columns from trace.npz or from memory.

A run's trace grows with its length (pmsm_seed: about 30 columns at 10 kHz, 2.4 MB per
simulated second), so the report and the plots never hold it whole. They read it through a
:class:`TraceSource`: ``chunks`` yields a few columns at a time, each chunk with a halo of
neighbouring rows for the centred windows of the torque ripple. A run in memory (the Python
API) is wrapped in :class:`MemoryTrace` and goes through the same code.

trace.npz is written the same way, column by column, from the row spool the emulator streams
(:func:`write_npz`): a standard ``np.load``-able file.
"""

from __future__ import annotations

import contextlib
import zipfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Protocol

import numpy as np

#: rows per chunk: a few MB per column at most, and one chunk for runs up to 6.5 s at 10 kHz
CHUNK_ROWS = 1 << 16


@dataclass
class Chunk:
    """Rows ``lo:hi`` of the trace; ``cols`` hold rows ``lo - left:hi + right`` (the halo)."""

    lo: int
    hi: int
    left: int
    cols: dict[str, np.ndarray]

    def core(self, name: str) -> np.ndarray:
        """Rows lo:hi of one column, without the halo."""
        return self.cols[name][self.left:self.left + self.hi - self.lo]


class TraceSource(Protocol):
    @property
    def names(self) -> tuple[str, ...]: ...

    @property
    def size(self) -> int: ...

    def chunks(self, names: Sequence[str], rows: int | None = None,
               halo: int = 0) -> Iterator[Chunk]:
        """Chunks of ``rows`` rows (default: the source's own) of the columns ``names``,
        each with up to ``halo`` rows of its neighbours on either side."""
        ...


class MemoryTrace:
    """A trace held in memory (``{name: 1-D array}``) as a :class:`TraceSource`."""

    def __init__(self, columns: Mapping[str, np.ndarray], rows: int = CHUNK_ROWS) -> None:
        self._cols = columns
        self.rows = rows
        t = columns.get("t")
        self._size = int(t.shape[0]) if t is not None else 0

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._cols)

    @property
    def size(self) -> int:
        return self._size

    def chunks(self, names: Sequence[str], rows: int | None = None,
               halo: int = 0) -> Iterator[Chunk]:
        rows = rows or self.rows
        for lo in range(0, self._size, rows):
            hi = min(lo + rows, self._size)
            a, b = max(lo - halo, 0), min(hi + halo, self._size)
            yield Chunk(lo, hi, lo - a, {n: np.asarray(self._cols[n])[a:b] for n in names})


class _ColumnReader:
    """Sequential reads of one .npy member of a zip (deflated or stored)."""

    def __init__(self, zf: zipfile.ZipFile, name: str) -> None:
        self._f: IO[bytes] = zf.open(name + ".npy")
        version = np.lib.format.read_magic(self._f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(self._f)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(self._f)
        if len(shape) != 1:
            raise ValueError(f"trace column {name} has shape {shape}, not one dimension")
        self.size = int(shape[0])
        self.dtype = np.dtype(dtype)
        self.pos = 0

    def read(self, n: int) -> np.ndarray:
        n = min(n, self.size - self.pos)
        raw = self._f.read(n * self.dtype.itemsize)
        self.pos += n
        return np.frombuffer(raw, dtype=self.dtype)

    def close(self) -> None:
        self._f.close()


class _FileTrace:
    """What the file-backed sources share: their column names and row count."""

    _names: tuple[str, ...]
    _size: int

    @property
    def names(self) -> tuple[str, ...]:
        return self._names

    @property
    def size(self) -> int:
        return self._size


class NpzTrace(_FileTrace):
    """trace.npz read column by column, chunk by chunk: memory bounded by the chunk size."""

    def __init__(self, path: str | Path, rows: int = CHUNK_ROWS) -> None:
        self.path = Path(path)
        self.rows = rows
        with zipfile.ZipFile(self.path) as zf:
            self._names = tuple(n[:-4] for n in zf.namelist() if n.endswith(".npy"))
            self._size = _ColumnReader(zf, "t").size if "t" in self._names else 0

    def chunks(self, names: Sequence[str], rows: int | None = None,
               halo: int = 0) -> Iterator[Chunk]:
        rows = rows or self.rows
        with zipfile.ZipFile(self.path) as zf:
            readers = {n: _ColumnReader(zf, n) for n in names}
            try:
                # a sliding window: the previous rows kept as the next chunk's left halo
                window = {n: np.zeros(0) for n in names}
                start = 0  # trace row of window[...][0]
                for lo in range(0, self._size, rows):
                    hi = min(lo + rows, self._size)
                    need = min(hi + halo, self._size)
                    for n, r in readers.items():
                        got = r.read(need - (start + window[n].size))
                        window[n] = np.concatenate([window[n], got]) if window[n].size else got
                    a = max(lo - halo, 0)
                    yield Chunk(lo, hi, lo - a,
                                {n: w[a - start:need - start] for n, w in window.items()})
                    keep = max(hi - halo, 0)
                    window = {n: w[keep - start:] for n, w in window.items()}
                    start = keep
            finally:
                for r in readers.values():
                    r.close()


class SpoolTrace(_FileTrace):
    """The emulator's row spool read chunk by chunk: the report's trace where trace.npz could
    not be written (a full disk keeps the spool). A partly written last row is left out."""

    def __init__(self, path: str | Path, rows: int = CHUNK_ROWS) -> None:
        self.path = Path(path)
        self.rows = rows
        with open(self.path, "rb") as f:
            self._names = tuple(f.readline().decode().strip().split(","))
            self._body = f.tell()
        self._width = 8 * len(self._names)
        self._size = (self.path.stat().st_size - self._body) // self._width

    def chunks(self, names: Sequence[str], rows: int | None = None,
               halo: int = 0) -> Iterator[Chunk]:
        rows = rows or self.rows
        index = [self._names.index(n) for n in names]
        with open(self.path, "rb") as f:
            for lo in range(0, self._size, rows):
                hi = min(lo + rows, self._size)
                a, b = max(lo - halo, 0), min(hi + halo, self._size)
                f.seek(self._body + a * self._width)
                block = np.frombuffer(f.read((b - a) * self._width), dtype="<f8")
                block = block.reshape(b - a, len(self._names))
                yield Chunk(lo, hi, lo - a, {n: np.ascontiguousarray(block[:, i])
                                             for n, i in zip(names, index, strict=True)})


Trace = TraceSource | Mapping[str, np.ndarray]


def as_source(trace: Trace) -> TraceSource:
    """A :class:`TraceSource` for a trace given as a source or as ``{name: array}``."""
    if isinstance(trace, Mapping):
        return MemoryTrace(trace)
    return trace


def last(trace: Trace, name: str) -> float | None:
    """The last value of one column (None for an empty trace)."""
    src = as_source(trace)
    value = None
    for c in src.chunks([name]):
        value = float(c.core(name)[-1])
    return value


def interp(trace: Trace, x: np.ndarray, name: str) -> np.ndarray:
    """``np.interp(x, t, trace[name])`` read chunk by chunk (each chunk with one row of overlap,
    so that every x between two samples finds both)."""
    src = as_source(trace)
    x = np.asarray(x, dtype=float)
    out = np.full(x.shape, np.nan)
    first_t = first_v = last_v = None
    for c in src.chunks(["t", name], halo=1):
        t, v = c.cols["t"][c.left:], c.cols[name][c.left:]  # rows lo .. hi (+1)
        if first_t is None:
            first_t, first_v = float(t[0]), float(v[0])
        inside = (x >= t[0]) & (x <= t[-1])
        out[inside] = np.interp(x[inside], t, v)
        last_v = float(v[-1])
    if first_t is None:
        return out
    out[x < first_t] = first_v
    out[np.isnan(out)] = last_v  # after the last sample
    return out


def envelope(trace: Trace, names: Sequence[str], points: int = 2000) -> dict[str, np.ndarray]:
    """A plotting view of at most ``2 * points`` rows per column: each bucket of consecutive
    rows gives its minimum and its maximum in time order (a line drawn through them covers the
    same pixels as the full trace). ``t`` is each bucket's first and last time."""
    src = as_source(trace)
    n = src.size
    cols = [c for c in dict.fromkeys(["t", *names])]
    if n <= 2 * points:
        out: dict[str, list[np.ndarray]] = {c: [] for c in cols}
        for ch in src.chunks(cols):
            for c in cols:
                out[c].append(ch.core(c))
        return {c: np.concatenate(v) if v else np.zeros(0) for c, v in out.items()}
    bucket = -(-n // points)
    rows = max(bucket, CHUNK_ROWS // bucket * bucket)  # whole buckets per chunk
    parts: dict[str, list[np.ndarray]] = {c: [] for c in cols}
    for ch in src.chunks(cols, rows=rows):
        m = ch.hi - ch.lo
        full = m // bucket * bucket
        for c in cols:
            v = ch.core(c)
            groups = [v[:full].reshape(-1, bucket)] if full else []
            rest = [v[full:]] if m > full else []
            for g in groups + [r[None, :] for r in rest]:
                if c == "t":
                    pair = np.stack([g[:, 0], g[:, -1]], axis=1)
                else:
                    lo_i, hi_i = g.argmin(axis=1), g.argmax(axis=1)
                    rows_i = np.arange(g.shape[0])
                    first = np.minimum(lo_i, hi_i)
                    second = np.maximum(lo_i, hi_i)
                    pair = np.stack([g[rows_i, first], g[rows_i, second]], axis=1)
                parts[c].append(pair.reshape(-1))
    return {c: np.concatenate(v) for c, v in parts.items()}


def write_npz(spool: Path, npz: Path, rows: int = CHUNK_ROWS,
              derived: Mapping[str, Callable[[np.ndarray], np.ndarray]] | None = None) -> None:
    """trace.npz (deflated, as ``np.savez_compressed``) from the row spool: one pass splits the
    rows into per-column files beside it, a second streams each into the archive. A partly
    written last row is dropped. ``derived`` adds columns computed from ``t``, chunk by chunk
    (the speed reference). Raises OSError (a full disk); the caller removes the partial
    file."""
    extra = dict(derived or {})
    with open(spool, "rb") as f:
        names = f.readline().decode().strip().split(",")
        body = f.tell()
        width = 8 * len(names)
        total = (spool.stat().st_size - body) // width
        columns = [*names, *extra]
        parts = [npz.with_name(f"{npz.name}.{i}.part") for i in range(len(columns))]
        t_col = names.index("t") if "t" in names else None
        try:
            with contextlib.ExitStack() as stack:
                files = [stack.enter_context(open(p, "wb")) for p in parts]
                for lo in range(0, total, rows):
                    n = min(rows, total - lo)
                    block = np.frombuffer(f.read(n * width), dtype="<f8").reshape(n, -1)
                    for i in range(len(names)):
                        files[i].write(np.ascontiguousarray(block[:, i]).tobytes())
                    for fp, fn in zip(files[len(names):], extra.values(), strict=True):
                        t = block[:, t_col] if t_col is not None else np.empty(0)
                        fp.write(np.asarray(fn(t), dtype="<f8").tobytes())
            with zipfile.ZipFile(npz, "w", compression=zipfile.ZIP_DEFLATED,
                                 allowZip64=True) as zf:
                for name, part in zip(columns, parts, strict=True):
                    _write_member(zf, name, part, total)
        finally:
            for p in parts:
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()


def _write_member(zf: zipfile.ZipFile, name: str, part: Path, n: int) -> None:
    header: dict[str, Any] = {"descr": "<f8", "fortran_order": False, "shape": (n,)}
    with zf.open(name + ".npy", "w", force_zip64=True) as out, open(part, "rb") as src:
        np.lib.format.write_array_header_1_0(out, header)
        while block := src.read(1 << 20):
            out.write(block)


__all__ = ["CHUNK_ROWS", "Chunk", "MemoryTrace", "NpzTrace", "SpoolTrace", "Trace",
           "TraceSource",
           "as_source", "envelope", "interp", "last", "write_npz"]
