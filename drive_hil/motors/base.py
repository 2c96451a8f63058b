"""What a motor kind is: one registry entry naming everything that varies with the motor.

A kind brings its scenario table (validated from a dataclass), its parameters, the emulator's
plant adapter, the controller's control stage and its report series. Nothing else in drive-hil
switches on the motor kind: the nodes receive an adapter or a stage, the report and the plots
ask the kind. docs/architecture.md shows a new kind added in four files.
"""

from __future__ import annotations

import dataclasses
import importlib
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from drive_hil.config import Scenario
from drive_hil.errors import ConfigError
from drive_hil.trace import Trace

if TYPE_CHECKING:  # the nodes' seams, for mypy only: the registry loads no node code
    from drive_hil.controller.stages import ControlStage
    from drive_hil.emulator.adapters import PlantAdapter

Series = dict[str, list[float]]
PlantFactory = Callable[[Scenario], "PlantAdapter"]
StageFactory = Callable[[Scenario], "ControlStage"]


def resolve(ref: str | Callable[..., Any], what: str) -> Callable[..., Any]:
    """A factory named ``"module:attr"`` (imported on first use, as python-can's BACKENDS),
    or the factory itself."""
    if not isinstance(ref, str):
        return ref
    module, _, attr = ref.partition(":")
    try:
        return typing.cast(Callable[..., Any], getattr(importlib.import_module(module), attr))
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"{what} {ref!r} cannot be loaded: {exc}") from exc


def _no_estimates(sc: Scenario, series: Series, trace: Trace) -> dict[str, Any]:
    return {}


def _no_check(sc: Scenario) -> None:
    return None


def _no_measures(sc: Scenario, trace: Trace) -> dict[str, Any]:
    return {}


def _no_criteria(sc: Scenario, track: dict[str, Any],
                 measures: dict[str, Any]) -> list[tuple[str, float | None, float]]:
    return []


@dataclass(frozen=True)
class MotorKind:
    """One motor kind. ``plant(sc)`` builds the emulator's plant adapter
    (:class:`drive_hil.emulator.adapters.PlantAdapter`), ``stage(sc)`` the controller's control
    stage (:class:`drive_hil.controller.stages.ControlStage`)."""

    name: str
    description: str
    #: the ``[motor.<name>]`` (and ``[controller.model]``) table: a dataclass whose fields
    #: carry their defaults and limits
    table: type
    #: the emulator's plant adapter factory: ``"module:attr"`` (loaded only by the process
    #: that builds a plant) or the callable
    plant: str | PlantFactory
    #: the controller's control stage factory, likewise
    stage: str | StageFactory
    #: table -> the frozen parameter dataclass both peers may know (default: the table is it)
    to_params: Callable[[Any], Any] = field(default=lambda t: t)
    #: report.json "estimates": per published estimate, truth, initial, final, error
    estimates: Callable[[Scenario, Series, Trace], dict[str, Any]] = _no_estimates
    #: the plant trace's phase currents and applied voltages, for plots
    current_series: tuple[str, ...] = ()
    voltage_series: tuple[str, ...] = ()
    #: the lower panel of speed.png: a trace series and its reference (or None: torque)
    speed_companion: tuple[str, str] | None = None
    #: the kind's own ``[controller]`` keys (its gains, laws, estimators): a dataclass
    #: validated like ``table``; the controller finds it in ``sc.controller.settings``
    controller_table: type | None = None
    #: the kind's own ``[criteria]`` keys, in ``sc.criteria.settings``
    criteria_table: type | None = None
    #: report.json measures of the kind's own, from the trace (the SRM's torque_ripple)
    measures: Callable[[Scenario, Trace], dict[str, Any]] = _no_measures
    #: the kind's own pass criteria: (sc, tracking, measures) -> [(name, value, limit)];
    #: those on the tracking come right after the speed's final error, the others last
    tracking_criteria: Callable[[Scenario, dict[str, Any], dict[str, Any]],
                                list[tuple[str, float | None, float]]] = _no_criteria
    criteria: Callable[[Scenario, dict[str, Any], dict[str, Any]],
                       list[tuple[str, float | None, float]]] = _no_criteria
    #: estimates.png: (sc, series, trace, out, plt) -> path, or None
    estimates_plot: Callable[..., Any] | None = None
    #: parameter_drift faults it takes: fault parameter -> parameter field (any other is a
    #: configuration error: a fault that would change nothing is refused)
    driftable: dict[str, str] = field(default_factory=dict)
    #: checks across tables that only this kind needs (ConfigError)
    check: Callable[[Scenario], None] = _no_check
    #: v_dc -> the largest phase voltage its inverter applies, which a command must be able
    #: to carry on the wire (a v_dc beyond is refused); None: the kind does not say
    max_phase_voltage: Callable[[float], float] | None = None
    #: whether its bridge's legs need a dead time (inverter.dead_time_s); else it is refused
    dead_time: bool = True
    #: what the orchestrating process checks of the plant before any node starts (a plant
    #: of files: an FMU's mapping), ``"module:attr"`` loaded on use, or None
    preflight: str | Callable[[Scenario], None] | None = None
    #: the plant's own variables for the datasheet (an FMU's: name, causality, type, unit,
    #: description), ``"module:attr"`` loaded on use, or None
    plant_variables: str | Callable[[Scenario], list[dict[str, Any]]] | None = None
    #: the datasheet (drive-hil describe): parameter -> (symbol, unit, meaning)
    units: dict[str, tuple[str, str, str]] = field(default_factory=dict)
    #: the datasheet's conventions: angle zero, axes, transforms, what the wire's signals mean
    conventions: dict[str, str] = field(default_factory=dict)

    def make_plant(self, sc: Scenario) -> PlantAdapter:
        """The plant adapter of ``sc`` (its module imported on first use)."""
        factory: PlantFactory = resolve(self.plant, f"motor kind {self.name}: plant")
        return factory(sc)

    def check_plant(self, sc: Scenario) -> None:
        """The kind's preflight (ConfigError: one line, before any node starts)."""
        if self.preflight is not None:
            resolve(self.preflight, f"motor kind {self.name}: preflight")(sc)

    def variables(self, sc: Scenario) -> list[dict[str, Any]] | None:
        """The plant's own variables (:attr:`plant_variables`), or None."""
        if self.plant_variables is None:
            return None
        return resolve(self.plant_variables, f"motor kind {self.name}: variables")(sc)

    def make_stage(self, sc: Scenario) -> ControlStage:
        """The control stage of ``sc`` (its module imported on first use)."""
        factory: StageFactory = resolve(self.stage, f"motor kind {self.name}: stage")
        return factory(sc)

    def params_from(self, table: Any, path: str) -> Any:
        try:
            return self.to_params(table)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{path}: {exc}") from exc


def table_of(params: type, name: str, **extra: tuple[type, Any, str]) -> type:
    """A scenario table for a parameter dataclass: the same fields (types, defaults, limits)
    plus ``extra`` fields ``name=(type, default, comment)`` that select a variant."""
    hints = typing.get_type_hints(params)
    fields: list[Any] = [(f.name, hints[f.name], dataclasses.field(default=f.default,
                                                                   metadata=f.metadata))
                         for f in dataclasses.fields(params)]
    fields += [(k, t, dataclasses.field(default=d, metadata={"doc": doc}))
               for k, (t, d, doc) in extra.items()]
    return dataclasses.make_dataclass(name, fields, frozen=True)
