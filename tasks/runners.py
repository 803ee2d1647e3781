"""The task runner that spreads a stage's mapped batches, chosen by ``ServiceConfig`` (``service:`` in the config).

* ``thread``: Prefect's ``ThreadPoolTaskRunner`` in the flow's process (``thread_workers`` at a time).
* ``dask``: prefect-dask's ``DaskTaskRunner`` on the cluster at ``dask_address``, or on a temporary
  ``distributed.LocalCluster`` of ``dask_workers`` started for the stage and closed after it.

The runner is entered around one mapped stage inside the running flow, not set on the flow: the
config is only known once the flow has resolved it, and the other stages (SfM, the 3DGS trainers)
keep running where they ran, in the flow's process or their own killable subprocess.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from prefect.futures import wait
from prefect.states import State
from prefect.task_runners import TaskRunner, ThreadPoolTaskRunner
from prefect.utilities.annotations import unmapped

from bim_align.errors import InputError
from bim_align.scaleout import ServiceConfig


def make_task_runner(service: ServiceConfig) -> TaskRunner:
    """A fresh (not yet started) task runner for ``service.task_runner``."""
    if service.task_runner == "thread":
        return ThreadPoolTaskRunner(max_workers=service.thread_workers)
    try:
        from prefect_dask import DaskTaskRunner
    except ImportError as e:  # pragma: no cover - a dependency of the package
        raise InputError(
            "service.task_runner is 'dask' but prefect-dask is not installed: "
            "`pip install prefect-dask` (or use service.task_runner: thread)"
        ) from e
    from tasks.local_api import ephemeral_api_url

    local_api = ephemeral_api_url()
    if service.dask_address:
        if local_api is not None:
            raise InputError(
                f"service.dask_address is set but this run uses Prefect's ephemeral API ({local_api}), which "
                "the cluster's workers cannot reach: start a Prefect server (`prefect server start`), set "
                "PREFECT_API_URL here and on the workers, or leave dask_address unset for a local cluster"
            )
        return DaskTaskRunner(address=service.dask_address)
    cluster: dict[str, Any] = {
        "n_workers": service.dask_workers,
        "threads_per_worker": 1,
        "processes": service.dask_processes,
        "dashboard_address": None,
    }
    if local_api is not None and service.dask_processes:
        # worker processes would otherwise each start an ephemeral API of their own (minutes on 2 cores)
        cluster["env"] = {"PREFECT_API_URL": local_api}
    return DaskTaskRunner(cluster_class="distributed.LocalCluster", cluster_kwargs=cluster)


def map_states(
    task: Any, service: ServiceConfig, mapped: dict[str, Sequence[Any]], static: dict[str, Any]
) -> list[State]:
    """``task.map`` over ``mapped`` (equal-length lists) with ``static`` keyword arguments, on the
    runner ``service`` names; waits for every run and returns their final states, in order.

    Call it inside a flow run: the task runs are the flow run's children in the UI. The default
    (``thread`` with one worker) calls the task once per item in the flow's own thread, as a single
    stage task was run: its timeout can then interrupt it, which a worker thread's cannot."""
    if service.task_runner == "thread" and service.thread_workers == 1:
        n = len(next(iter(mapped.values()), []))
        return [task(**{k: v[i] for k, v in mapped.items()}, **static, return_state=True) for i in range(n)]
    runner = make_task_runner(service)
    with runner:
        futures = runner.map(task, {**mapped, **{k: unmapped(v) for k, v in static.items()}})
        wait(futures)
        return [f.state for f in futures]
