"""Errors a user can cause. The CLI turns them into one clear line and exit status 2."""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class HilError(Exception):
    """Base class of drive-hil's user-facing errors."""


class PlantError(HilError):
    """The plant failed mid-run (an FMU whose step returned an error): the rig's failure;
    the run ends with the outputs off and its records kept."""


class ConfigError(HilError):
    """A bad scenario file, --set override or command-line value."""


class BusSpecError(HilError):
    """A bus spec string that cannot be parsed or opened."""


class LeakRefused(HilError):
    """udp_multicast would send frames off this machine; refused (use --lan to allow)."""


class SignalRangeError(ValueError):
    """A physical value outside the range the DBC gives its signal."""


class Interrupted(BaseException):
    """SIGINT or SIGTERM arrived: a node stops at once, keeps its records, reports why."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    """"did you mean X? " for the closest of ``choices`` (stdlib difflib), else "": the start
    of a one-line error's hint, before its list of what is known."""
    close = difflib.get_close_matches(word, list(choices), n=1)
    return f"did you mean {close[0]}? " if close else ""
