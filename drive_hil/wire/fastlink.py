"""The compiled frame link: drive-hil's lean links (udp_multicast, socketcan) with the receive
path in C (``_fastlink``, built by ``pip install`` where a compiler is found).

:class:`CompiledLink` is a :class:`~drive_hil.wire.frames.FrameLink` around an open
:class:`~drive_hil.wire.mcast.McastLink` or :class:`~drive_hil.wire.socketcan.SocketcanLink`
(which keeps the socket): the same frames, the same counts, but each ``recv`` is one call into
C that drops the node's own echoes (within a time window, not a count) and decodes the
datagram. :meth:`CompiledLink.recv_checked` also gives, for the messages named at its
creation, the verdict of :func:`drive_hil.wire.e2e.accept` (length, CRC, range, E2E sequence):
the controller's sensor frames arrive checked. Where the extension is not built,
:func:`compiled_link` returns None and the node keeps its Python link.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from drive_hil.wire import mcast
from drive_hil.wire.e2e import E2EReceiver, E2EStatus
from drive_hil.wire.frames import FLAG_EXTENDED, Frame
from drive_hil.wire.socketcan import SocketcanLink

try:
    import drive_hil.wire._fastlink as _fastlink
except ImportError:  # built without a compiler: the Python links
    _fastlink = None  # type: ignore[assignment]

#: (ts, CAN ID, data, flags, index of the checked message or -1, reason, values)
CheckedFrame = tuple[float, int, bytes, int, int, str | None, tuple[float, ...] | None]


def available() -> bool:
    return _fastlink is not None


def layout(codec: Any) -> tuple[int, int, int, int, tuple[tuple[Any, ...], ...]]:
    """A compiled codec's layout for the C codecs, every signal from the DBC by position."""
    sigs = tuple((s.start, s.length, s.signed, s.scale, s.offset, s.minimum, s.maximum)
                 for s in codec.layouts)
    return (codec.frame_id, codec.length, codec.counter_index, codec.index["E2E_CRC"], sigs)


def link_config(link: mcast.McastLink | SocketcanLink) -> dict[str, Any]:
    """The C side's view of a lean link: its socket and, for udp_multicast, python-can's
    datagram layout piece by piece."""
    cfg: dict[str, Any] = {"fd": link.fileno(), "fd_frames": int(link.fd),
                           "busy_poll_s": float(link.busy_poll_s)}
    if isinstance(link, mcast.McastLink):
        cfg.update(transport="udp", dest=(link.group, link.port), mp_head=mcast._HEAD,
                   mp_id=mcast._ID, mp_flags=mcast._FLAGS_STD, mp_data=mcast._DATA,
                   mp_tail_classic=mcast._TAIL_CLASSIC, mp_tail_fd=mcast._TAIL_FD,
                   filter_ids=None if link._ids is None else tuple(sorted(link._ids)))
    else:
        cfg.update(transport="socketcan", filter_ids=None)
    return cfg


class CompiledLink:
    """A lean link's receive and send path in C (see the module's docstring)."""

    def __init__(self, inner: mcast.McastLink | SocketcanLink, checked: Iterable[Any] = (),
                 max_delta_counter: int = 3) -> None:
        assert _fastlink is not None
        self.inner = inner
        self.codecs = list(checked)
        self.max_delta_counter = max_delta_counter
        cfg = link_config(inner) | {"checked": tuple(layout(c) for c in self.codecs),
                                    "e2e_max_delta": max_delta_counter}
        self._c = _fastlink.FastLink(cfg)
        if isinstance(inner, mcast.McastLink):
            for datagram in inner._sent:  # sent before: their echoes may still come
                self._c.remember(datagram)
        self._ids: frozenset[int] | None = getattr(inner, "_ids", None)
        self.bad_datagrams = 0
        self.fd = inner.fd

    def fileno(self) -> int:
        return self.inner.fileno()

    def send(self, can_id: int, data: bytes) -> None:
        self._c.send(can_id, bytes(data))

    def pack_send(self, index: int, counter: int, values: tuple[float, ...]) -> bytes:
        """Pack the checked message ``index`` (every signal's value by DBC position; the E2E
        ones are ignored) with the E2E counter and CRC, send it; returns the payload."""
        data: bytes = self._c.pack_send(index, counter, values)
        return data

    def _decoded(self, ts: float, datagram: bytes) -> Frame | None:
        """A datagram laid out otherwise than python-can writes it: Python's decoder."""
        frame = mcast.unpack_frame(datagram, ts)
        if frame is None:
            self.bad_datagrams += 1
            return None
        ids = self._ids
        if ids is not None and (frame[1] not in ids or frame[3] & FLAG_EXTENDED):
            return None
        return frame

    def recv(self, timeout: float | None) -> Frame | None:
        got = self._c.recv_raw(timeout)
        while got is not None:
            ts, fid, data, flags, idx = got[:5]
            if idx != -2:
                return ts, fid, data, flags
            frame = self._decoded(ts, data)
            if frame is not None:
                return frame
            got = self._c.recv_raw(0.0)
        return None

    def recv_checked(self, timeout: float | None) -> CheckedFrame | None:
        got: CheckedFrame | None = self._c.recv_checked(timeout)
        while got is not None and got[4] == -2:
            frame = self._decoded(got[0], got[2])
            if frame is not None:  # checked by the node itself: index -1
                return (*frame, -1, None, None)
            got = self._c.recv_checked(0.0)
        return got

    def reset_checks(self) -> None:
        self._c.reset_checks()

    def merge_e2e(self, receivers: dict[str, E2EReceiver]) -> None:
        """Add the C receivers' counts to the node's receivers of the same messages."""
        for codec, counts in zip(self.codecs, self._c.e2e(), strict=True):
            rx = receivers.get(codec.name)
            if rx is None:
                continue
            *statuses, lost = counts
            for status, n in zip(E2EStatus, statuses, strict=True):
                rx.counts[status] += n
            rx.lost += lost

    @property
    def returns_own_frames(self) -> bool:
        return bool(getattr(self.inner, "returns_own_frames", True))

    def set_filters(self, frame_ids: Iterable[int]) -> None:
        self._ids = frozenset(frame_ids)
        self.inner.set_filters(self._ids)
        self._c.set_filter_ids(tuple(sorted(self._ids)))

    def stats(self) -> dict[str, int]:
        c = self._c.stats()
        if isinstance(self.inner, mcast.McastLink):
            return {"bad_datagrams": self.inner.bad_datagrams + self.bad_datagrams,
                    "own_echoes": self.inner.own_echoes + c["own_echoes"]}
        return {"bad_frames": self.inner.bad_frames + c["bad_frames"]}

    def close(self) -> None:
        self.inner.close()


def compiled_link(link: Any, checked: Iterable[Any] = ()) -> CompiledLink | None:
    """``link`` with its receive path compiled, or None where that cannot be (the extension
    is not built, or the link is not one of drive-hil's lean links)."""
    if _fastlink is None or not isinstance(link, mcast.McastLink | SocketcanLink):
        return None
    return CompiledLink(link, checked)
