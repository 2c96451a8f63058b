"""drive-hil sweep on a Dask cluster (issue 17): the same summary as the local pool, a dead
worker retried once then reported lost, clear errors."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from drive_hil.errors import ConfigError, HilError
from drive_hil.host import netns
from drive_hil.sweep import Case, run_case

distributed = pytest.importorskip("distributed")

from drive_hil.cluster import RESOURCE, run_on_dask  # noqa: E402

DRIVE_HIL = Path(sys.executable).parent / "drive-hil"


def _cases(n: int, tmp: Path) -> list[Case]:
    return [Case(i, f"case{i}", {"k": str(i)}, "unused.toml", (), str(tmp / f"case{i}"),
                 "udp_multicast:239.74.163.2", False) for i in range(n)]


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return [{k: v for k, v in row.items() if k != "wall_time_s"}  # measured wall time
                for row in csv.DictReader(f)]


@pytest.mark.netns
@pytest.mark.skipif(not netns.available(), reason="no private network namespace")
def test_the_same_sweep_gives_the_same_summary_on_the_pool_and_a_local_cluster(
        tmp_path: Path) -> None:
    args = ["sweep", "pmsm_known", "--grid", "controller.k_w2=140,100",
            "--grid", "load.torque_nm=0.5,1.0", "--set", "run.duration_s=0.2"]
    pool = subprocess.run([str(DRIVE_HIL), *args, "--out", str(tmp_path / "pool")],
                          capture_output=True, text=True, timeout=600)
    dask = subprocess.run([str(DRIVE_HIL), *args, "--out", str(tmp_path / "dask"),
                           "--scheduler", "local"], capture_output=True, text=True,
                          timeout=600)
    assert pool.returncode in (0, 1) and dask.returncode == pool.returncode, dask.stderr
    a, b = _rows(tmp_path / "pool" / "summary.csv"), _rows(tmp_path / "dask" / "summary.csv")
    assert len(a) == 4 and all(r["exit_status"] in ("0", "1") for r in a)
    assert a == b  # every figure to the last digit, in grid order
    assert (tmp_path / "dask" / "k_w2=100__torque_nm=1.0" / "report.json").exists()


def test_a_worker_that_dies_is_retried_once_and_then_reported_lost(tmp_path: Path) -> None:
    marker = tmp_path / "died-once"

    def dies_once_on_case_0_always_on_case_1(case: Case) -> dict[str, Any]:
        if case.index == 1 or (case.index == 0 and not marker.exists()):
            marker.touch()
            os._exit(1)  # the worker process dies under the task
        return {"run": case.name, **case.combo, "exit_status": 0, "passed": True}

    # one slot: each run alone on its worker, so a death is the dying run's own (with more
    # slots a retried run may wait behind another run on a worker that run then kills)
    rows = run_on_dask(_cases(3, tmp_path), "local", False,
                       task=dies_once_on_case_0_always_on_case_1, workers=1)
    assert [r["run"] for r in rows] == ["case0", "case1", "case2"]
    assert rows[0]["passed"] is True, rows[0]  # retried on a fresh worker, then fine
    assert rows[1]["passed"] is False and rows[1]["problem"].startswith("lost")
    assert rows[2]["passed"] is True


def test_a_task_that_raises_is_a_row_with_its_reason(tmp_path: Path) -> None:
    def broken(case: Case) -> dict[str, Any]:
        raise ValueError(f"bad case {case.index}")

    rows = run_on_dask(_cases(2, tmp_path), "local", False, task=broken, workers=2)
    assert [r["problem"] for r in rows] == ["task failed: ValueError: bad case 0",
                                            "task failed: ValueError: bad case 1"]


def test_workers_without_the_hil_resource_are_refused(tmp_path: Path) -> None:
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster, \
            pytest.raises(HilError, match=f"no worker offers the resource '{RESOURCE}'"):
        run_on_dask(_cases(1, tmp_path), cluster.scheduler_address, False, run_case)


@pytest.mark.parametrize("address", ["tcp://127.0.0.1:9", "foo"])
def test_an_unreachable_or_malformed_scheduler_is_one_line(tmp_path: Path,
                                                           address: str) -> None:
    # Dask's connect timeout, short: a closed port is retried until it runs out
    r = subprocess.run([str(DRIVE_HIL), "sweep", "pmsm_known", "--grid", "run.seed=1,2",
                        "--out", str(tmp_path / "x"), "--scheduler", address],
                       capture_output=True, text=True, timeout=120,
                       env={**os.environ, "DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "2s"})
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot connect" in lines[0], r.stderr


def test_without_dask_the_error_says_what_to_install(monkeypatch: pytest.MonkeyPatch,
                                                     tmp_path: Path) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed fails
    with pytest.raises(ConfigError, match=r"pip install 'drive-hil\[cluster\]'"):
        run_on_dask(_cases(1, tmp_path), "local", False, run_case)
