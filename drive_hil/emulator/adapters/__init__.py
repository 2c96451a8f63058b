"""What the emulator node needs of a plant: one adapter per motor kind (this package's
modules; a kind is registered in :mod:`drive_hil.motors`).

The node owns timing, frames, faults and the safe state; an adapter owns the motor's state,
the inverter it sits behind, its sensors' raw values and its trace columns.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from drive_hil.units import TWO_PI

#: the direction of each phase's axis in the stationary frame
PHASE_ANGLE = {"a": 0.0, "b": TWO_PI / 3.0, "c": -TWO_PI / 3.0}
PHASE_INDEX = {"a": 0, "b": 1, "c": 2}


class PlantAdapter(Protocol):
    """One motor behind its inverter and sensors, as the emulator node drives it."""

    @property
    def trace_names(self) -> tuple[str, ...]:
        """The columns of the plant trace (trace.npz), "t" first."""
        ...

    @property
    def estimate_sets(self) -> dict[str, tuple[str, ...]]:
        """EstimateSet name -> ControllerEstimates signals
        (drive_hil.models.<kind>.ESTIMATE_SETS)."""
        ...

    #: the plant's parameter dataclass as it is now (a drift fault changes it)
    params: Any

    def initial(self) -> tuple[float, ...]: ...
    def stepper(self) -> Callable[..., Any]: ...
    def angle_speed(self, x: tuple[float, ...]) -> tuple[float, float]: ...
    def phase_currents(self, x: tuple[float, ...]) -> tuple[float, float, float]: ...
    def command(self, u_a: float, u_b: float, u_c: float) -> tuple[tuple[float, ...], bool]: ...
    def outputs_off(self) -> tuple[float, ...]: ...
    def full_input(self, u: tuple[float, ...], t_load: float) -> tuple[float, ...]: ...
    def trace_row(self, t: float, x: tuple[float, ...], u: tuple[float, ...],
                  t_load: float) -> tuple[float, ...]: ...
    def open_phase(self, x: tuple[float, ...], phase: str) -> tuple[float, ...]: ...
    def drift(self, parameter: str, factor: float) -> None: ...
