"""Errors a user can cause. The CLI turns them into one clear line and exit status 2."""


class HilError(Exception):
    """Base class of drive-hil's user-facing errors."""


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
