"""SIGINT and SIGTERM in a node process, from its start to its exit.

A group Ctrl-C reaches each node two or three times (the terminal's signal to the process
group, then ``drive-hil run`` forwarding it). The first signal inside the run loop interrupts
the loop there (:class:`~drive_hil.errors.Interrupted`), so the node switches its outputs off
and writes its results; any other signal, one before the loop, a repeat, one while the
results are written, is remembered and never interrupts the writing. A signal that came
before the loop is delivered at the loop's start (:meth:`NodeSignals.pending`). Stdlib only:
the CLI installs it before any heavy import.
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator
from typing import Any

from drive_hil.errors import Interrupted

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class NodeSignals:
    def __init__(self) -> None:
        self.signum: int | None = None
        self.armed = False
        self.delivered = False

    def install(self) -> NodeSignals:
        for s in STOP_SIGNALS:
            signal.signal(s, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum is None:
            self.signum = signum
        if self.armed and not self.delivered:
            self.delivered = True
            raise Interrupted(self.signum)

    def pending(self) -> int | None:
        """A signal that came before the loop: delivered once, from inside it."""
        if self.signum is not None and not self.delivered:
            self.delivered = True
            return self.signum
        return None

    @contextlib.contextmanager
    def loop(self) -> Iterator[None]:
        """Inside: the first signal interrupts. Outside: signals are only remembered."""
        self.armed = True
        try:
            yield
        finally:
            self.armed = False


#: the node process's one instance (installed by the CLI for the node commands)
NODE = NodeSignals()
