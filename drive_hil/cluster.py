"""``drive-hil sweep --scheduler ADDRESS|local``: a sweep's runs as tasks on a Dask cluster.

Each task is :func:`drive_hil.sweep.run_case`: one ``drive-hil run`` on the worker (its own
two processes, its own private network namespace on udp_multicast, or the worker's own vcan),
writing its run folder on the worker and returning its summary row (the report's figures).
The client gathers the rows in grid order into summary.csv and summary.md, as the local pool
does.

- Concurrency: every task asks for one unit of the worker resource ``hil``; a worker started
  with ``--resources hil=N`` runs at most N HIL runs at once. A run is two busy processes, so
  N = cores / 2 (docs/cluster.md). ``--scheduler local`` starts a ``LocalCluster`` with one
  such worker per two cores (at least two workers).
- A worker that dies mid-task: Dask runs the task again on another worker; after a second
  loss (``distributed.scheduler.allowed-failures`` = 1 here; a remote scheduler takes it from
  its own configuration) the run is a row with ``problem`` "lost", never a lost sweep. A run
  that fails is a row with its reason (``run_case`` never raises).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from drive_hil.errors import ConfigError, HilError

#: the worker resource one HIL run takes
RESOURCE = "hil"
#: how often the scheduler may lose a worker under one task before the task is lost
ALLOWED_FAILURES = 1


def _dask() -> Any:
    try:
        import dask
        import distributed
    except ImportError:
        raise ConfigError("--scheduler needs Dask: pip install 'drive-hil[cluster]' "
                          "(dask[distributed])") from None
    return dask, distributed


def local_cluster(workers: int | None = None) -> Any:
    """A ``LocalCluster`` of one-thread worker processes, each offering ``hil=1``."""
    dask, distributed = _dask()
    n = workers or max(2, (os.cpu_count() or 2) // 2)
    dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_FAILURES})
    # on loopback: a local cluster opens no port to the network
    return distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                    resources={RESOURCE: 1}, dashboard_address=None,
                                    host="127.0.0.1", silence_logs=40)


def run_on_dask(cases: list[Any], scheduler: str, progress: bool,
                task: Callable[[Any], dict[str, Any]],
                workers: int | None = None) -> list[dict[str, Any]]:
    """Run ``task(case)`` (the sweep's :func:`drive_hil.sweep.run_case`) for every case on
    the cluster at ``scheduler`` (``local``: a LocalCluster here); the rows in grid order
    (``case.index``)."""
    _, distributed = _dask()
    from tqdm import tqdm

    fn = task
    cluster = local_cluster(workers) if scheduler == "local" else None
    try:
        # how long to try a scheduler: Dask's own setting (distributed.comm.timeouts.connect,
        # DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT; 30 s by default)
        client = distributed.Client(cluster if cluster is not None else scheduler)
    except (OSError, ValueError, TypeError) as exc:  # unreachable, or not an address
        if cluster is not None:
            cluster.close()
        raise HilError(f"--scheduler {scheduler}: cannot connect: {exc} (an address is "
                       "tcp://HOST:PORT, or 'local')") from exc
    rows: list[dict[str, Any] | None] = [None] * len(cases)
    try:
        slots = int(sum((w.get("resources") or {}).get(RESOURCE, 0)
                        for w in client.scheduler_info()["workers"].values()))
        if slots < 1:
            raise HilError(f"--scheduler {scheduler}: no worker offers the resource "
                           f"{RESOURCE!r}; start workers with --resources {RESOURCE}=N "
                           "(N = cores / 2, docs/cluster.md)")
        # At most as many runs in flight as the cluster has slots: a task waits here, not
        # queued on a worker, so a worker that dies takes only the run it was running (and
        # that run alone counts the death towards its one retry).
        pending = list(cases)
        index: dict[str, Any] = {}

        def submit_next() -> Any:
            case = pending.pop(0)
            # pure=False: a case is a run to do, not a value Dask may share between keys
            fut = client.submit(fn, case, key=f"drive-hil-{case.index}-{case.name}",
                                pure=False, resources={RESOURCE: 1})
            index[fut.key] = case
            return fut

        running = distributed.as_completed([submit_next() for _ in range(min(slots,
                                                                              len(cases)))])
        with tqdm(total=len(cases), unit="run", disable=not progress,
                  desc="sweep (dask)") as bar:
            passed = 0
            for fut in running:
                case = index[fut.key]
                try:
                    row = fut.result()
                except distributed.KilledWorker:
                    row = _lost(case, "lost: its worker died twice while running it")
                except Exception as exc:  # the task itself failed (run_case does not)
                    row = _lost(case, f"task failed: {type(exc).__name__}: {exc}")
                rows[case.index] = row
                passed += bool(row.get("passed"))
                bar.update(1)
                bar.set_postfix(passed=passed)
                if pending:
                    running.add(submit_next())
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return [r for r in rows if r is not None]


def _lost(case: Any, why: str) -> dict[str, Any]:
    return {"run": case.name, **case.combo, "exit_status": None, "passed": False,
            "problem": why, "run_dir": str(Path(case.run_dir))}
