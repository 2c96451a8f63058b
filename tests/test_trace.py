"""The trace read in bounded memory: chunks with halos, trace.npz written column by column, and
the report's measures over chunks against the same measures over the whole arrays."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from drive_hil.records import TRACE_NPZ, TRACE_SPOOL
from drive_hil.trace import MemoryTrace, NpzTrace, envelope, interp, last, write_npz

NAMES = ("t", "omega_m", "i_d", "t_e", "t_load")


def _spool(path: Path, cols: dict[str, np.ndarray], torn_bytes: int = 0) -> None:
    rows = np.stack([cols[n] for n in cols], axis=1).astype("<f8")
    with open(path, "wb") as f:
        f.write((",".join(cols) + "\n").encode())
        f.write(rows.tobytes())
        f.write(b"\x01" * torn_bytes)  # a row the emulator was writing when it stopped


def _columns(n: int, seed: int = 1) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 1e-4
    return {"t": t, "omega_m": 100 * np.tanh(t * 20) + rng.normal(0, 0.1, n),
            "i_d": rng.normal(0, 0.2, n), "t_e": 1 + 0.05 * np.sin(2 * np.pi * 400 * t),
            "t_load": np.where(t > 0.2, 1.0, 0.0)}


def test_trace_npz_from_the_spool_loads_as_numpy_and_drops_a_torn_row(tmp_path: Path) -> None:
    cols = _columns(10_001)
    _spool(tmp_path / TRACE_SPOOL, cols, torn_bytes=13)
    write_npz(tmp_path / TRACE_SPOOL, tmp_path / TRACE_NPZ, rows=999)
    with np.load(tmp_path / TRACE_NPZ) as z:
        assert tuple(z.files) == NAMES
        for n in NAMES:
            assert np.array_equal(z[n], cols[n]), n
    assert not list(tmp_path.glob("*.part"))  # the column files went


@pytest.mark.parametrize(("rows", "halo"), [(1, 0), (7, 3), (1000, 250), (4096, 0),
                                            (70_000, 10)])
def test_chunks_with_halos_are_the_arrays_slices(tmp_path: Path, rows: int, halo: int) -> None:
    cols = _columns(5000 if rows < 10 else 12_345)
    np.savez_compressed(tmp_path / "x.npz", **cols)  # type: ignore[arg-type]
    n = cols["t"].size
    for src in (NpzTrace(tmp_path / "x.npz"), MemoryTrace(cols)):
        assert src.size == n
        seen = 0
        for c in src.chunks(["t", "t_e"], rows=rows, halo=halo):
            a, b = max(c.lo - halo, 0), min(c.hi + halo, n)
            assert c.lo == seen and c.left == c.lo - a
            assert np.array_equal(c.cols["t_e"], cols["t_e"][a:b])
            assert np.array_equal(c.core("t"), cols["t"][c.lo:c.hi])
            seen = c.hi
        assert seen == n


def test_interp_and_last_read_in_chunks_equal_numpy(tmp_path: Path) -> None:
    cols = _columns(20_000)
    np.savez(tmp_path / "x.npz", **cols)  # type: ignore[arg-type]
    x = np.concatenate([[-1.0, 0.0], np.random.default_rng(3).uniform(-0.1, 2.2, 5000),
                        cols["t"][::997], [cols["t"][-1], 5.0]])
    want = np.interp(x, cols["t"], cols["omega_m"])
    for src in (NpzTrace(tmp_path / "x.npz", rows=1234), MemoryTrace(cols, rows=777)):
        assert np.array_equal(interp(src, x, "omega_m"), want)
        assert last(src, "t_load") == cols["t_load"][-1]
    assert last(MemoryTrace({"t": np.zeros(0)}), "t") is None


def test_the_envelope_keeps_every_bucket_extreme() -> None:
    cols = _columns(1_000_003)
    cols["i_d"][123_457] = 50.0  # one spike must survive the decimation
    env = envelope(MemoryTrace(cols), ["i_d", "omega_m"], points=2000)
    assert env["t"].size == env["i_d"].size <= 2 * 2000 + 2
    assert env["i_d"].max() == 50.0 and env["i_d"].min() == cols["i_d"].min()
    assert env["omega_m"].max() == cols["omega_m"].max()
    assert np.all(np.diff(env["t"]) >= 0)  # drawn in time order
    short = envelope(MemoryTrace(_columns(100)), ["t_e"])
    assert np.array_equal(short["t_e"], _columns(100)["t_e"])  # short traces are as they are


def _whole_array_tracking(t: np.ndarray, err: np.ndarray, i_d: np.ndarray, window: float,
                          i_d_ref: float) -> tuple[float, float, float, float]:
    final = t >= t[-1] - window
    return (float(np.sqrt(np.mean(err**2))), float(np.max(np.abs(err))),
            float(abs(np.mean(err[final]))), float(abs(np.mean(i_d[final] - i_d_ref))))


@pytest.mark.parametrize("rows", [None, 1000, 4099])
def test_report_measures_over_chunks_equal_the_whole_array_ones(tmp_path: Path,
                                                               rows: int | None) -> None:
    """One chunk gives the whole-array numbers to the last bit; many chunks agree to 1e-12."""
    from drive_hil.motors.srm import torque_ripple
    from drive_hil.references import SpeedReference
    from drive_hil.report import tracking
    from drive_hil.scenario import load_scenario
    from drive_hil.units import RPM

    sc = load_scenario("pmsm_seed")
    cols = _columns(20_000)
    ref = SpeedReference(sc.reference)
    w_ref = np.array([ref.speed(float(ti)) for ti in cols["t"]])
    err = (cols["omega_m"] - w_ref) / RPM
    want = _whole_array_tracking(cols["t"], err, cols["i_d"], sc.criteria.final_window_s,
                                 sc.reference.i_d_a)
    np.savez(tmp_path / "x.npz", **cols)  # type: ignore[arg-type]
    src = NpzTrace(tmp_path / "x.npz", **({"rows": rows} if rows else {}))
    got = tracking(sc, src)
    got4 = (got["speed_rms_error_rpm"], got["speed_max_error_rpm"],
            got["speed_final_error_rpm"], got["i_d_final_error_a"])
    if rows is None:
        assert got4 == want
        assert tracking(sc, cols) == got  # a dict in memory goes the same way
    else:
        assert got4 == pytest.approx(want, rel=1e-12, abs=0)
    srm = load_scenario("srm_trapezoid")  # the torque ripple is the SRM's measure
    whole = torque_ripple(srm, cols)
    assert whole is not None
    assert torque_ripple(srm, src) == pytest.approx(whole, rel=1e-12, abs=0)


def _peak_mib(tmp: Path, n: int) -> float:
    """numpy's and Python's peak memory while finalize writes trace.npz from an n-row spool
    and the report and the plots read it."""
    from drive_hil.motors.srm import torque_ripple
    from drive_hil.report import tracking
    from drive_hil.scenario import load_scenario

    sc = load_scenario("pmsm_seed")
    tmp.mkdir()
    _spool(tmp / TRACE_SPOOL, _columns(n))
    tracemalloc.start()
    try:
        write_npz(tmp / TRACE_SPOOL, tmp / TRACE_NPZ)
        src = NpzTrace(tmp / TRACE_NPZ)
        tracking(sc, src)
        torque_ripple(load_scenario("srm_trapezoid"), src)
        envelope(src, ["omega_m", "i_d", "t_e", "t_load"])
        return tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()


def test_report_and_plots_of_a_long_trace_stay_in_bounded_memory(tmp_path: Path) -> None:
    """13 s and 52 s at 10 kHz: four times the rows, and the same peak memory (chunks)."""
    short = _peak_mib(tmp_path / "short", 1 << 17)
    long = _peak_mib(tmp_path / "long", 1 << 19)
    whole_long = (1 << 19) * len(NAMES) * 8 / 2**20  # 20 MiB of columns
    assert long < 1.1 * short + 0.5, f"peak {long:.1f} MiB against {short:.1f} MiB"
    assert long < 0.5 * whole_long


def test_trace_npz_carries_the_speed_reference_of_every_row(tmp_path: Path) -> None:
    """omega_ref: the scenario's reference at each row's t, from the spool (drive-hil run)
    and from memory (the in-process API)."""
    from drive_hil import api
    from drive_hil.references import SpeedReference
    from drive_hil.scenario import load_scenario

    sc = load_scenario("scenarios/pmsm_seed.toml", ["run.duration_s=0.02"])
    api.run_in_process(sc, out=tmp_path / "mem")
    spool = tmp_path / "trace.spool"
    with open(spool, "wb") as f:
        f.write(b"t,x\n" + np.column_stack([np.arange(5) * 0.01, np.ones(5)]).tobytes())
    from drive_hil.references import reference_column

    write_npz(spool, tmp_path / "spooled.npz", rows=2,
              derived={"omega_ref": reference_column(sc.reference)})
    ref = SpeedReference(sc.reference)
    for path in (tmp_path / "mem" / "trace.npz", tmp_path / "spooled.npz"):
        with np.load(path) as z:
            want = [ref.speed(float(t)) for t in z["t"]]
            assert z["omega_ref"].tolist() == want, path
