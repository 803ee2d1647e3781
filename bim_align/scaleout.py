"""Scale-out settings: which task runner spreads the per-image work, and how the survey is cut into batches.

Pure config and list handling; the runners themselves are Prefect's (``tasks/runners.py``). The
runner never changes a result: a batch writes only its own images' files, and the merge step puts
the batches back in survey order, so ``thread`` with one worker, ``thread`` with many and ``dask``
produce the same run folder (tests/test_dask_runner.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

from pydantic import Field

from bim_align.configbase import StageConfig


class ServiceConfig(StageConfig):
    """How the survey flow spreads its per-image stages (M0 and depth, refined masks) over workers."""

    task_runner: Literal["thread", "dask"] = "thread"
    """``thread``: batches run in the flow's process (``thread_workers`` at a time); ``dask``: batches are
    Dask tasks (prefect-dask's ``DaskTaskRunner``) on the cluster at ``dask_address``, or on a temporary
    local cluster of ``dask_workers`` when no address is given."""
    dask_address: str | None = None
    """Scheduler of an existing Dask cluster, e.g. ``tcp://dask-scheduler:8786`` (workers must see the run
    folder at the same path: a shared volume)."""
    dask_workers: int = Field(2, ge=1, le=1024)
    """Workers of the temporary local cluster (when ``dask_address`` is not set)."""
    dask_processes: bool = True
    """Temporary local cluster: one process per worker (True) or threads of this process (False)."""
    thread_workers: int = Field(1, ge=1, le=256)
    """Batches at a time with the ``thread`` runner; 1 runs them one after another, as a single task did."""
    batch_size: int = Field(8, ge=1, le=100_000)
    """Images per mapped task: small enough to spread, large enough that each task's set-up (reading
    the sparse model, building the segmenter) is paid rarely."""


def image_batches(names: Sequence[str], batch_size: int) -> list[list[str]]:
    """``names`` cut into consecutive batches of at most ``batch_size``, in order; never empty (one empty
    batch for no names, so the merge step always has a batch to name the stage's models)."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be at least 1 (got {batch_size})")
    names = list(names)
    return [names[i : i + batch_size] for i in range(0, len(names), batch_size)] or [[]]
