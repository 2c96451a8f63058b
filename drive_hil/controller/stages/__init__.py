"""The controller's seam: one control stage per motor kind (this package's modules; a kind is
registered in :mod:`drive_hil.motors`).

The node owns frames, E2E, sample pairing, silence and publishing; a stage turns one complete
sensor sample into phase voltages and holds everything that is about the motor and its
control: transforms, laws, estimators, references. It knows nothing of the bus or the clock.
"""

from __future__ import annotations

from typing import Protocol


class ControlStage(Protocol):
    """One control step per sensor sample."""

    @property
    def estimate_sets(self) -> dict[str, tuple[str, ...]]:
        """EstimateSet name -> ControllerEstimates signals this stage publishes (empty:
        none)."""
        ...

    @property
    def publishes(self) -> bool:
        """The stage has estimates to publish every
        ``controller.estimate.publish_period_s``."""
        ...

    def reset(self) -> None:
        """Back to the state before the first sample."""

    def step(self, k: int, theta_m: float, omega_m: float,
             currents: tuple[float, float, float]) -> tuple[float, float, float]:
        """Sample k (simulated time k * period): mechanical angle [rad] and speed [rad/s],
        phase currents [A] -> phase-to-neutral voltages [V] to hold until the next sample
        (a non-finite value switches the outputs off)."""
        ...

    def estimates(self) -> dict[str, float]:
        """The current estimates by ControllerEstimates signal name."""
        ...

    def estimator_resets(self) -> int:
        """How often an estimator diverged and was reset."""
        ...
