"""The control stage of an FMU plant: the PMSM's (seed 001), on the machine the scenario
says the FMU stands for."""

from __future__ import annotations

from drive_hil.config import Scenario
from drive_hil.controller.stages.pmsm import PmsmStage
from drive_hil.models.fmu import as_pmsm


def FmuStage(sc: Scenario) -> PmsmStage:
    return PmsmStage(as_pmsm(sc))
