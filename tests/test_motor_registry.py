"""The motor seam is real: a third motor kind, a toy DC motor written here in a few lines, is
added through the registry alone (no file of drive-hil changes) and runs closed loop over the
bus, both nodes and the report."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, ClassVar

import pytest

from drive_hil import motors
from drive_hil.config import Scenario
from drive_hil.emulator.plant.rk4 import rk4_stepper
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
        return rk4_stepper(dc_derivatives, self.params, self.sc.run.control_period_s,
                           self.sc.plant.substeps)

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


@dataclass(frozen=True)
class DcGains:
    """The DC toy's own [controller] keys: the two loops' bandwidths and the current limit."""

    speed_bandwidth: float = field(default=100.0, metadata={"min": 0.0, "exclusive": True})
    speed_integral: float = field(default=2000.0, metadata={"min": 0.0})
    current_bandwidth: float = field(default=1000.0, metadata={"min": 0.0, "exclusive": True})
    i_max: float = field(default=10.0, metadata={"min": 0.0, "exclusive": True})


class DcStage:
    """Cascaded PI: speed to current, current to armature voltage; gains from [controller]."""

    estimate_sets: ClassVar[dict[str, tuple[str, ...]]] = {}
    publishes = False

    def __init__(self, sc: Scenario) -> None:
        self.p, self.dt = sc.controller_model(), sc.run.control_period_s
        self.g: DcGains = sc.controller.settings
        self.w_ref = sc.reference.speed_rpm * RPM
        self.reset()

    def reset(self) -> None:
        self.iw = self.ii = 0.0

    def step(self, k: int, theta_m: float, omega_m: float,
             currents: tuple[float, float, float]) -> tuple[float, float, float]:
        p, g, dt = self.p, self.g, self.dt
        e_w = self.w_ref - omega_m
        i_ref = p.j * g.speed_bandwidth / p.k * e_w + p.j * g.speed_integral / p.k * self.iw
        if abs(i_ref) < g.i_max:  # below the drive's 30 A trip; no wind-up while limited
            self.iw += e_w * dt
        i_ref = max(-g.i_max, min(g.i_max, i_ref))
        e_i = i_ref - currents[0]
        self.ii += e_i * dt
        v = (p.l * g.current_bandwidth * e_i + p.r * g.current_bandwidth * self.ii
             + p.k * omega_m)
        return 0.5 * v, -0.5 * v, 0.0

    def estimates(self) -> dict[str, float]:
        return {}

    def estimator_resets(self) -> int:
        return 0


@pytest.fixture
def dc_kind() -> Iterator[motors.MotorKind]:
    kind = motors.register(motors.MotorKind(
        name="dc", description="toy DC motor (test)", table=DcParams, plant=DcAdapter,
        stage=DcStage, controller_table=DcGains, current_series=("i_a",),
        voltage_series=("v",)))
    yield kind
    motors.unregister("dc")


def dc_scenario(controller: dict[str, Any] | None = None, **motor: float) -> Scenario:
    return scenario_from_dict({
        "name": "dc_toy",
        "run": {"duration_s": 0.3, "control_period_s": 1e-4},
        "motor": {"kind": "dc", "dc": dict(motor)},
        "controller": controller or {},
        "reference": {"kind": "step", "speed_rpm": 600.0},
        "criteria": {"speed_final_error_rpm": 1.0},
    })


def test_the_toy_gets_its_gains_from_controller_through_its_own_table(dc_kind: Any) -> None:
    assert dc_scenario().controller.settings == DcGains()
    sc = dc_scenario({"speed_bandwidth": 50.0, "reset_after_s": 0.1})
    assert sc.controller.settings.speed_bandwidth == 50.0  # its own key
    assert sc.controller.reset_after_s == 0.1  # a key every controller has
    with pytest.raises(ConfigError, match=r"controller\.i_max: must be > 0"):
        dc_scenario({"i_max": 0.0})
    # the PMSM's gains are not the toy's: one line, with what it does take
    with pytest.raises(ConfigError, match=r"unknown key k_w1 in \[controller\].*speed_bandwidth"):
        dc_scenario({"k_w1": 1.0})
    with pytest.raises(ConfigError, match=r"unknown key torque_ripple in \[criteria\]"):
        scenario_from_dict({"motor": {"kind": "dc"}, "criteria": {"torque_ripple": 0.1}})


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
    with pytest.raises(ConfigError,
                       match=r"motor\.kind: 'bldc' is not one of fmu, pmsm, srm, dc"):
        scenario_from_dict({"motor": {"kind": "bldc"}})
    with pytest.raises(ConfigError, match="registered already"):
        motors.register(dataclasses.replace(dc_kind, description="another"))
    assert math.isfinite(dc_scenario().motor.params.k)
