"""A motor handed over as an FMU (FMI 2.0 or 3.0 co-simulation, through fmpy): its registry
entry.

drive-hil's controller drives it as the PMSM it stands for (seed 001's laws and estimators),
so the report, the criteria and the plots are the PMSM's, on the machine the table names.
docs/fmu.md.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drive_hil.config import Scenario
from drive_hil.errors import ConfigError
from drive_hil.models.fmu import FmuParams, as_pmsm
from drive_hil.motors import pmsm as pmsm_kind
from drive_hil.motors import register
from drive_hil.motors.base import Series, Trace


def estimates(sc: Scenario, series: Series, trace: Trace) -> dict[str, Any]:
    return pmsm_kind.estimates(as_pmsm(sc), series, trace)


def estimates_plot(sc: Scenario, series: Series, trace: Any, out: Path, plt: Any) -> Any:
    return pmsm_kind.estimates_plot(as_pmsm(sc), series, trace, out, plt)


def check(sc: Scenario) -> None:
    """What an FMU plant cannot do here is refused before anything runs."""
    if sc.plant.safe_state == "open" and not sc.plant_params().inputs.output_enable:
        raise ConfigError('plant.safe_state "open" needs the bridge\'s diodes inside the plant:'
                          ' map the FMU\'s enable input (motor.fmu.inputs.output_enable), or '
                          'set plant.safe_state = "short" (outputs off: the zero voltage '
                          'vector)')
    if not sc.inverter.ideal:
        raise ConfigError("[inverter]: dead time and drops are not modelled for an FMU plant")
    if sc.load.passive:
        raise ConfigError(f"load.kind {sc.load.kind}: a passive load is not modelled for an "
                          "FMU plant (give it to the FMU, or use an active load)")
    for i, f in enumerate(sc.faults):
        if f.kind == "open_phase":
            raise ConfigError(f"faults[{i}] (open_phase): an FMU plant's windings are its own")


if TYPE_CHECKING:  # mypy checks the factories named below against the nodes' Protocols
    from drive_hil.controller.stages.fmu import FmuStage
    from drive_hil.emulator.adapters.fmu import FmuAdapter
    from drive_hil.motors.base import PlantFactory, StageFactory

    _plant: PlantFactory = FmuAdapter
    _stage: StageFactory = FmuStage

# the PMSM's entry (its series, tables, criteria, limits, datasheet), with the FMU's plant,
# table and checks in place of the PMSM's
KIND = register(dataclasses.replace(
    pmsm_kind.KIND,
    name="fmu",
    description="a motor handed over as an FMU (FMI 2.0 or 3.0 co-simulation through "
                "fmpy), driven as seed 001's PMSM",
    table=FmuParams,
    plant="drive_hil.emulator.adapters.fmu:FmuAdapter",
    stage="drive_hil.controller.stages.fmu:FmuStage",
    estimates=estimates,
    estimates_plot=estimates_plot,
    driftable={},  # an FMU's parameters are its own
    check=check,
    preflight="drive_hil.emulator.adapters.fmu:preflight_start",
    plant_variables="drive_hil.emulator.adapters.fmu:variables",
    units={**pmsm_kind.KIND.units,
           "path": ("", "", "the .fmu file, or builtin:pmsm (drive-hil's PMSM as an FMU)")},
))
