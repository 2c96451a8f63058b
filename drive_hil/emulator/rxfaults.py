"""Command-side wire faults applied by the emulator as it receives (``applied_by =
"emulator"``): any controller under test, a foreign one too, meets them, and the node's own
code stays as it is: the faults sit in a frame link wrapped around the real one.

A command frame that reaches the emulator passes through :class:`drive_hil.faults.WireFaults`
as if it had crossed a faulty wire: dropped, corrupted, given a wrong CRC or counter,
duplicated or held back (delay, released when its time comes). Other frames pass unchanged.
"""

from __future__ import annotations

import collections
from collections.abc import Callable

from drive_hil.faults import WireFaults
from drive_hil.wire.frames import Frame, FrameLink


class FaultyReceiveLink:
    """A :class:`FrameLink` whose received commands (``cmd_id``) meet ``faults``.
    ``sim_time()`` gives the simulated time that opens and closes the fault windows;
    ``wall_s()`` the wall clock of delays; ``on_inject(i, data)`` is told of each injection
    and the command it hit."""

    def __init__(self, inner: FrameLink, faults: WireFaults, cmd_id: int, length: int,
                 name: str,
                 sim_time: Callable[[], float], wall_s: Callable[[], float],
                 on_inject: Callable[[int, bytes], None]) -> None:
        self.inner = inner
        self.faults = faults
        self.cmd_id = cmd_id
        self.length = length
        self.name = name
        self.sim_time = sim_time
        self.wall_s = wall_s
        self.on_inject = on_inject
        self._ready: collections.deque[Frame] = collections.deque()

    # the rest of the interface is the inner link's
    def send(self, can_id: int, data: bytes) -> None:
        self.inner.send(can_id, data)

    def set_filters(self, ids: object) -> None:
        self.inner.set_filters(ids)  # type: ignore[arg-type]

    def close(self) -> None:
        self.inner.close()

    def stats(self) -> dict[str, int]:
        stats = getattr(self.inner, "stats", None)
        return dict(stats()) if callable(stats) else {}

    def recv(self, timeout: float | None) -> Frame | None:
        deadline = None if timeout is None else self.wall_s() + max(0.0, timeout)
        while True:
            self._release()
            if self._ready:
                return self._ready.popleft()
            now = self.wall_s()
            wait = None if deadline is None else max(0.0, deadline - now)
            due = self.faults.next_due()
            if due is not None:  # wake for the next delayed frame
                wait = max(0.0, due - now) if wait is None else min(wait, max(0.0, due - now))
            frame = self.inner.recv(wait)
            if frame is not None:
                self._take(frame)
                continue
            self._release()
            if self._ready:
                return self._ready.popleft()
            if deadline is not None and self.wall_s() >= deadline:
                return None

    def _take(self, frame: Frame) -> None:
        ts, fid, data, flags = frame
        if fid != self.cmd_id or len(data) != self.length:
            # not a command, or one of a wrong length: the node counts it, no fault applies
            self._ready.append(frame)
            return
        before = len(self.faults.log)
        out = self.faults.sent(self.name, bytes(data), self.sim_time(), self.wall_s())
        for i, _ in self.faults.log[before:]:
            self.on_inject(i, bytes(data))
        self._ready.extend((ts, fid, d, flags) for _, d in out)

    def _release(self) -> None:
        for _, d in self.faults.due(self.wall_s()):
            self._ready.append((self.wall_s(), self.cmd_id, d, 0))
