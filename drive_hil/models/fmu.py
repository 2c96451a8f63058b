"""A motor handed over as an FMU (FMI 2.0 or 3.0 co-simulation): what both peers may know.

The FMU is the plant; drive-hil's controller drives it as the PMSM it stands for. So the
table names the FMU, maps its variables to the emulator's roles by name, and carries the
machine's nominal parameters. Those are set on the FMU where it has variables of the same
names (``set_parameters``), and they are the controller's model and the report's truth.
docs/fmu.md.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from drive_hil.models.pmsm import PmsmParams

#: the reference FMU (drive-hil's own PMSM), built on first use with the C compiler
BUILTIN = "builtin:pmsm"


@dataclass(frozen=True)
class FmuInputs:
    """``[motor.fmu.inputs]``: the FMU's input variables for the star phase voltages, the
    load torque and (optional) the bridge's enable."""

    u_a: str = "u_a"
    u_b: str = "u_b"
    u_c: str = "u_c"
    t_load: str = "t_load"
    #: optional ("" for none): an input that switches the FMU's own bridge off (0) or on
    #: (1); with it, outputs off is the FMU's open bridge (plant.safe_state "open")
    output_enable: str = ""


@dataclass(frozen=True)
class FmuOutputs:
    """``[motor.fmu.outputs]``: the FMU's output variables for the mechanical angle and speed,
    the phase currents and (optional, "" for none) the electromagnetic torque."""

    theta_m: str = "theta_m"
    omega_m: str = "omega_m"
    i_a: str = "i_a"
    i_b: str = "i_b"
    i_c: str = "i_c"
    t_e: str = "t_e"


@dataclass(frozen=True)
class FmuParams:
    """``[motor.fmu]``: the FMU, its mapping and the machine it stands for (PMSM fields)."""

    #: the .fmu file (relative to the working directory), or "builtin:pmsm"
    path: str = BUILTIN
    inputs: FmuInputs = field(default_factory=FmuInputs)
    outputs: FmuOutputs = field(default_factory=FmuOutputs)
    #: set the machine's parameters below on the FMU variables of the same names
    set_parameters: bool = True
    #: FMU parameters for the initial speed [rad/s] and the RK4 substeps ("" for none)
    initial_speed: str = "omega_m0"
    substeps: str = "substeps"
    #: the FMU parameter for plant.v_dc ("" for none)
    dc_link: str = "v_dc"
    #: the machine (seed 001's PMSM by default): the controller's model, the report's truth
    r_s: float = PmsmParams.r_s
    l_d: float = PmsmParams.l_d
    l_q: float = PmsmParams.l_q
    psi_m: float = PmsmParams.psi_m
    n_p: int = PmsmParams.n_p
    j: float = PmsmParams.j
    b: float = PmsmParams.b

    def __post_init__(self) -> None:
        self.machine  # noqa: B018 (the PMSM's own checks)
        if not self.path:
            raise ValueError("path: name the .fmu file (or builtin:pmsm)")

    @property
    def machine(self) -> PmsmParams:
        return PmsmParams(**{f.name: getattr(self, f.name)
                             for f in dataclasses.fields(PmsmParams)})


def as_pmsm(sc: Any) -> Any:
    """The scenario with the FMU's machine as its PMSM: what the PMSM's control stage,
    estimates and plots take."""
    motor = dataclasses.replace(sc.motor, params=sc.motor.params.machine)
    return dataclasses.replace(sc, motor=motor)
