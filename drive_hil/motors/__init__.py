"""The motor registry: every motor kind drive-hil knows, found by name.

The built-in kinds are the modules of this package (``pmsm``, ``srm``); another package adds one
through the entry-point group ``drive_hil.motors`` (a module that calls :func:`register`), or a
program calls :func:`register` itself. :func:`emulator_node` and :func:`controller_node` build
the two nodes of a scenario with its kind's plant adapter and control stage.
"""

from __future__ import annotations

import importlib
import pkgutil
from typing import TYPE_CHECKING, Any

from drive_hil.config import Scenario
from drive_hil.errors import ConfigError
from drive_hil.motors.base import MotorKind, table_of
from drive_hil.wire.frames import FrameLink

if TYPE_CHECKING:
    import can

    from drive_hil.controller.node import ControllerNode
    from drive_hil.emulator.node import EmulatorNode

__all__ = ["MotorKind", "controller_node", "emulator_node", "get", "names", "register",
           "table_of", "unregister"]

_KINDS: dict[str, MotorKind] = {}
_discovered = False
_plugins_loaded = False
#: the built-in kinds' modules, in the order names() lists them first (whichever of them
#: another module happened to import first)
_BUILTIN: list[str] = []


def register(kind: MotorKind) -> MotorKind:
    """Add a motor kind (a name already taken is an error)."""
    if kind.name in _KINDS and _KINDS[kind.name] is not kind:
        raise ConfigError(f"motor kind {kind.name!r} is registered already")
    _KINDS[kind.name] = kind
    return kind


def unregister(name: str) -> None:
    _KINDS.pop(name, None)


def _discover(plugins: bool = True) -> None:
    """Register the built-in kinds, and with ``plugins`` those of other packages (entry
    points ``drive_hil.motors``: importlib.metadata, read only when a name needs them)."""
    global _discovered, _plugins_loaded
    if not _discovered:
        _discovered = True
        for mod in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
            if mod.name != "base":
                _BUILTIN.append(mod.name)
                importlib.import_module(f"{__name__}.{mod.name}")
    if plugins and not _plugins_loaded:
        _plugins_loaded = True
        from importlib.metadata import entry_points

        for ep in entry_points(group="drive_hil.motors"):
            ep.load()


def names() -> tuple[str, ...]:
    """The built-in kinds, then the others in the order they registered."""
    _discover()
    builtin = [n for n in _BUILTIN if n in _KINDS]
    return (*builtin, *(n for n in _KINDS if n not in builtin))


def get(name: str) -> MotorKind:
    _discover(plugins=False)
    if name not in _KINDS:
        _discover()
    try:
        return _KINDS[name]
    except KeyError:
        raise ConfigError(f"unknown motor kind {name!r}; known: {', '.join(names())}") from None


def emulator_node(sc: Scenario, bus: can.BusABC | FrameLink, plant: Any = None,
                  **kwargs: Any) -> EmulatorNode:
    """The emulator node of ``sc`` on ``bus``, with its motor kind's plant adapter."""
    from drive_hil.emulator.node import EmulatorNode

    if plant is None:
        plant = get(sc.motor.kind).make_plant(sc)
    return EmulatorNode(sc, bus, plant=plant, **kwargs)


def controller_node(sc: Scenario, bus: can.BusABC | FrameLink,
                    **kwargs: Any) -> ControllerNode:
    """drive-hil's controller node of ``sc`` on ``bus``, with its motor kind's control stage."""
    from drive_hil.controller.node import ControllerNode

    return ControllerNode(sc, bus, stage=get(sc.motor.kind).make_stage(sc), **kwargs)
