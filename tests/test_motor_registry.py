"""The motor seam is real: a third motor kind, a toy DC motor written here in a few lines, is
added through the registry alone (no file of drive-hil changes) and runs closed loop over the
bus, both nodes and the report."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, ClassVar

import pytest

from drive_hil import motors
from drive_hil.config import Scenario
from drive_hil.errors import ConfigError
from drive_hil.report import build_report
from drive_hil.scenario import scenario_from_dict
from drive_hil.units import RPM

from .helpers import run_nodes


@dataclass(frozen=True)
class DcParams:
    """A permanent-magnet DC motor: L di/dt = v - R i - k w, J dw/dt = k i - b w - T_L."""

    r: float = 1.0
    l: float = 1e-3  # noqa: E741 (the symbol)
    k: float = 0.1
    j: float = 1e-3
    b: float = 1e-5

    def __post_init__(self) -> None:
        if not (self.r > 0 and self.l > 0 and self.j > 0):
            raise ValueError("r, l and j must be positive")


def dc_derivatives(x: tuple[float, float, float], u: tuple[float, float],
                   p: DcParams) -> tuple[float, float, float]:
    i, w, _ = x
    v, t_load = u
    return (v - p.r * i - p.k * w) / p.l, (p.k * i - p.b * w - t_load) / p.j, w


class DcAdapter:
    """Armature between phases a and b; the bridge gives v = u_a - u_b within +-v_dc."""

    trace_names = ("t", "i_a", "omega_m", "theta_m", "t_e", "t_load", "v")
    estimate_sets: ClassVar[dict[str, tuple[str, ...]]] = {}

    def __init__(self, sc: Scenario) -> None:
        self.params, self.v_dc, self.sc = sc.plant_params(), sc.plant.v_dc, sc

    def initial(self) -> tuple[float, ...]:
        return (0.0, 0.0, 0.0)

    def stepper(self) -> Callable[..., Any]:
        p, n = self.params, self.sc.plant.substeps
        h = self.sc.run.control_period_s / n

        def step(x: Any, u: Any) -> Any:
            for _ in range(n):  # RK4
                k1 = dc_derivatives(x, u, p)
                k2 = dc_derivatives(tuple(a + h / 2 * b for a, b in zip(x, k1, strict=True)), u, p)
                k3 = dc_derivatives(tuple(a + h / 2 * b for a, b in zip(x, k2, strict=True)), u, p)
                k4 = dc_derivatives(tuple(a + h * b for a, b in zip(x, k3, strict=True)), u, p)
                x = tuple(a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
                          for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True))
            return x
        return step

    def angle_speed(self, x: Any) -> tuple[float, float]:
        return x[2], x[1]

    def phase_currents(self, x: Any) -> tuple[float, float, float]:
        return x[0], -x[0], 0.0

    def command(self, u_a: float, u_b: float, u_c: float) -> tuple[tuple[float, ...], bool]:
        v = u_a - u_b
        return (max(-self.v_dc, min(self.v_dc, v)),), abs(v) > self.v_dc

    def outputs_off(self) -> tuple[float, ...]:
        return (0.0,)

    def full_input(self, u: tuple[float, ...], t_load: float) -> tuple[float, ...]:
        return (u[0], t_load)

    def trace_row(self, t: float, x: Any, u: Any, t_load: float) -> tuple[float, ...]:
        return (t, *x, self.params.k * x[0], t_load, u[0])

    def open_phase(self, x: Any, phase: str) -> Any:
        return x

    def drift(self, parameter: str, factor: float) -> None:
        return None


class DcStage:
    """Cascaded PI: speed to current, current to armature voltage."""

    estimate_sets: ClassVar[dict[str, tuple[str, ...]]] = {}
    publishes = False

    def __init__(self, sc: Scenario) -> None:
        self.p, self.dt = sc.controller_model(), sc.run.control_period_s
        self.w_ref = sc.reference.speed_rpm * RPM
        self.reset()

    def reset(self) -> None:
        self.iw = self.ii = 0.0

    def step(self, k: int, theta_m: float, omega_m: float,
             currents: tuple[float, float, float]) -> tuple[float, float, float]:
        p, dt = self.p, self.dt
        e_w = self.w_ref - omega_m  # speed loop at 100 rad/s
        i_ref = p.j * 100.0 / p.k * e_w + p.j * 2000.0 / p.k * self.iw
        if abs(i_ref) < 10.0:  # below the drive's 30 A trip; no wind-up while limited
            self.iw += e_w * dt
        i_ref = max(-10.0, min(10.0, i_ref))
        e_i = i_ref - currents[0]  # current loop at 1000 rad/s
        self.ii += e_i * dt
        v = p.l * 1000.0 * e_i + p.r * 1000.0 * self.ii + p.k * omega_m
        return 0.5 * v, -0.5 * v, 0.0

    def estimates(self) -> dict[str, float]:
        return {}

    def estimator_resets(self) -> int:
        return 0


@pytest.fixture
def dc_kind() -> Iterator[motors.MotorKind]:
    kind = motors.register(motors.MotorKind(
        name="dc", description="toy DC motor (test)", table=DcParams, plant=DcAdapter,
        stage=DcStage, current_series=("i_a",), voltage_series=("v",)))
    yield kind
    motors.unregister("dc")


def dc_scenario(**motor: float) -> Scenario:
    return scenario_from_dict({
        "name": "dc_toy",
        "run": {"duration_s": 0.3, "control_period_s": 1e-4},
        "motor": {"kind": "dc", "dc": dict(motor)},
        "reference": {"kind": "step", "speed_rpm": 600.0},
        "criteria": {"speed_final_error_rpm": 1.0},
    })


def test_a_toy_dc_motor_added_through_the_registry_runs_closed_loop(dc_kind: Any) -> None:
    sc = dc_scenario(r=0.8)
    assert sc.motor.params == DcParams(r=0.8)  # the table is validated from the dataclass
    sc, e, c = run_nodes(sc, [], "registry-dc")
    assert e.exit_reason == "finished" and c.exit_reason == "finished"
    assert e.cycles == 3000 and c.samples == 3000
    w = e.trace["omega_m"]
    assert abs(w[-1] - 600 * RPM) < 1.0 * RPM  # it tracks: the loop is closed over the bus
    assert max(abs(v) for v in e.trace["i_a"]) > 1.0  # and the armature really carried current
    report = build_report(sc, "virtual", e.summary(), c.summary(), e.trace,
                          {"emulator": None, "controller": None}, e.wall_time_s, [])
    assert report["passed"], report["criteria"]
    assert report["motor"] == "dc"


def test_a_registered_kind_checks_its_table(dc_kind: Any) -> None:
    with pytest.raises(ConfigError, match=r"motor\.dc: r, l and j must be positive"):
        dc_scenario(l=-1.0)
    with pytest.raises(ConfigError, match=r"unknown key bogus in \[motor.dc\]"):
        dc_scenario(bogus=1.0)
    with pytest.raises(ConfigError, match=r"motor\.dc\.r: expected a number"):
        dc_scenario(r="high")  # type: ignore[arg-type]


def test_unknown_kinds_and_duplicates_are_errors(dc_kind: Any) -> None:
    with pytest.raises(ConfigError, match=r"motor\.kind: 'bldc' is not one of pmsm, srm, dc"):
        scenario_from_dict({"motor": {"kind": "bldc"}})
    with pytest.raises(ConfigError, match="registered already"):
        motors.register(dataclasses.replace(dc_kind, description="another"))
    assert math.isfinite(dc_scenario().motor.params.k)
