"""Passive loads inside the model: a coast-down under Coulomb plus viscous friction and under
a fan against their closed forms; a passive load never starts or reverses a rotor; the
compiled engine leaves them to the Python one; a run with one passes its criteria."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from drive_hil import api
from drive_hil.emulator.adapters.pmsm import PmsmAdapter
from drive_hil.emulator.adapters.srm import SrmAdapter
from drive_hil.emulator.engine import compiled_cannot_run
from drive_hil.scenario import load_scenario
from drive_hil.units import RPM

DT = 1e-4


def adapter(cls: type, scenario: str, *sets: str) -> object:
    return cls(load_scenario(f"scenarios/{scenario}.toml",
                             ["run.control_period_s=1e-4", "plant.substeps=4", *sets]))


def coast(a: object, u: tuple[float, ...], w0: float, seconds: float) -> list[tuple[float, ...]]:
    step = a.stepper()  # type: ignore[attr-defined]
    x = a.initial()  # type: ignore[attr-defined]
    x = (*x[:-2], w0, x[-1])
    xs = [x]
    for _ in range(round(seconds / DT)):
        x = step(x, u)
        xs.append(x)
    return xs


def test_friction_stops_a_coasting_rotor_at_the_closed_form_instant_and_holds_it() -> None:
    """The SRM with every phase off: J dw/dt = -T_c - (b + B_v) w, stopping at
    t* = J / B ln(1 + B w0 / T_c), then at rest for good (never reversed)."""
    a = adapter(SrmAdapter, "srm_load", 'load.kind="friction"', "load.coulomb_nm=2.0",
                "load.viscous_nms=0.02")
    p = a.params  # type: ignore[attr-defined]
    t_c, bb, w0 = 2.0, p.b + 0.02, 300 * RPM
    xs = coast(a, (-200.0, -200.0, -200.0, 0.0), w0, 2.0)
    t_stop = p.j / bb * math.log(1 + bb * w0 / t_c)
    for k, x in enumerate(xs):
        t = k * DT
        if t < t_stop - DT:
            expected = (w0 + t_c / bb) * math.exp(-bb * t / p.j) - t_c / bb
            assert x[3] == pytest.approx(expected, rel=1e-9, abs=1e-9)
        elif t > t_stop + DT:
            assert x[3] == 0.0
    stopped = next(k for k, x in enumerate(xs) if x[3] == 0.0)
    assert abs(stopped * DT - t_stop) <= DT
    assert len({x[4] for x in xs[stopped:]}) == 1  # the angle stays put


def test_a_fan_slows_the_rotor_as_its_closed_form_and_never_reverses_it() -> None:
    """The PMSM behind the open bridge (no current): J dw/dt = -k w^2 - b w, so
    w(t) = b w0 e / (b + k w0 (1 - e)), e = exp(-b t / J)."""
    a = adapter(PmsmAdapter, "pmsm_known", 'load.kind="fan"', "load.fan_k=2e-4")
    p = a.params  # type: ignore[attr-defined]
    k_fan, w0 = 2e-4, 600 * RPM
    xs = coast(a, (math.nan, math.nan, 0.0), w0, 0.5)
    for n, x in enumerate(xs):
        e = math.exp(-p.b * n * DT / p.j)
        assert x[2] == pytest.approx(p.b * w0 * e / (p.b + k_fan * w0 * (1 - e)), rel=1e-9)
        assert x[2] > 0


@pytest.mark.parametrize(("active", "moves"), [(1.5, False), (-1.9, False), (2.5, True)])
def test_friction_holds_a_rotor_at_rest_until_the_drive_passes_the_coulomb_level(
        active: float, moves: bool) -> None:
    """An active load on top of friction (T_c = 2 N m) at rest: it stays stuck within the
    Coulomb level, and beyond it moves with the difference."""
    a = adapter(SrmAdapter, "srm_load", 'load.kind="friction"', "load.coulomb_nm=2.0")
    xs = coast(a, (-200.0, -200.0, -200.0, active), 0.0, 0.05)
    if not moves:
        assert all(x[3] == 0.0 for x in xs)
    else:  # the active load turns it backwards against the 2 N m of friction
        p = a.params  # type: ignore[attr-defined]
        assert xs[1][3] == pytest.approx(-(active - 2.0) / p.j * DT, rel=1e-3)


def test_the_compiled_engine_leaves_passive_loads_to_the_python_one() -> None:
    sc = load_scenario("scenarios/pmsm_known.toml", ['load.kind="fan"', "load.fan_k=1e-4"])
    assert "passive load" in compiled_cannot_run(SimpleNamespace(sc=sc))  # type: ignore[arg-type]


def test_a_run_against_friction_tracks_its_reference() -> None:
    rep = api.run_in_process("pmsm_known", overrides=[
        "run.duration_s=0.3", 'load.kind="friction"', "load.coulomb_nm=0.3",
        "load.viscous_nms=1e-3"])
    assert rep.passed, rep.problems
