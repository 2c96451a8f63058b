"""Which engine a node runs: ``DRIVE_HIL_ENGINE`` = ``auto`` (the default: compiled code
where it is built and the run allows it), ``compiled`` or ``python``.

Both nodes read it: the emulator's real-time and lockstep loops
(:mod:`drive_hil.emulator.engine`) and the controller's frame path
(:mod:`drive_hil.wire.fastlink`). Every report says which engine ran, and why.
"""

from __future__ import annotations

import os

from drive_hil.errors import ConfigError

ENGINE_VARIABLE = "DRIVE_HIL_ENGINE"
ENGINE_CHOICES = ("auto", "compiled", "python")


def requested() -> str:
    """``DRIVE_HIL_ENGINE``, checked: a wrong value is a configuration error."""
    value = os.environ.get(ENGINE_VARIABLE, "auto").strip().lower() or "auto"
    if value not in ENGINE_CHOICES:
        raise ConfigError(f"{ENGINE_VARIABLE}={value!r} is not one of "
                          f"{', '.join(ENGINE_CHOICES)}")
    return value
