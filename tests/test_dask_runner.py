"""The per-image stages (M0 and depth, refined masks) mapped over image batches on a Dask cluster give the
sequential result.

A 6-photo synthetic survey laid out as a run folder from its ground truth (no SfM: seconds), the
library's one-batch ``run_m0_and_depth`` and ``run_refined_masks`` in one folder, and in another the
survey flow's mapped stages (``_Pipeline.call_mapped``: batches of 2 on prefect-dask's
``DaskTaskRunner``) on a ``distributed.LocalCluster`` of 2 worker processes: the same masks, depth
maps, calibration and mask summary, byte for byte.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bim_align.priors.config import PriorsConfig
from bim_align.priors.synthetic_inputs import run_folder_from_survey
from bim_align.scaleout import ServiceConfig, image_batches

N_IMAGES = 6


@pytest.fixture(scope="module")
def survey_dir(tmp_path_factory) -> Path:
    from bim_align.synthetic.config import SynthConfig
    from bim_align.synthetic.generate import generate_survey

    d = tmp_path_factory.mktemp("dask-survey") / "survey"
    generate_survey(
        d, seed=3, cfg=SynthConfig(n_images=N_IMAGES, width=160, height=120, supersample=1, atlas_size=512)
    )
    return d


def _outputs(run_dir: Path) -> dict[str, bytes]:
    """Every M0 mask and depth map of a run folder, by relative path, and its calibration views."""
    pri = run_dir / "priors"
    files = {str(p.relative_to(pri)): p.read_bytes() for p in sorted(pri.glob("masks/M*/*.png"))}
    files.update({str(p.relative_to(pri)): p.read_bytes() for p in sorted(pri.glob("depth/*.npy"))})
    for name in ("calibration", "summary"):
        files[name] = json.dumps(json.loads((pri / f"{name}.json").read_text()), sort_keys=True).encode()
    return files


def _mapped_flow():
    """A flow that runs only the survey flow's two mapped stages (the stages before them are laid out)."""
    from prefect import flow

    from bim_align.priors.stage import refined_masks_batches
    from flows.survey import _Pipeline
    from tasks import stages as T

    @flow(name="test-mapped-m0-depth")
    def mapped(run_dir: str, survey_dir: str, service: dict) -> dict:
        inp = run_folder_from_survey(survey_dir, run_dir, seed=0)
        p = _Pipeline(inp.run, "test-dask", {}, isolate=False, stop_after=None)
        svc = ServiceConfig.model_validate(service)
        batches = image_batches([r.name for r in inp.survey.images], svc.batch_size)
        art = p.call_mapped(
            "m0-and-depth",
            T.m0_depth_batch_task,
            T.m0_depth_merge_task,
            svc,
            batches,
            survey=inp.survey,
            recon=inp.recon,
            dense=inp.dense,
            building=inp.building,
            cfg=PriorsConfig(),
            run=inp.run,
            segmenter=None,
        )
        refined = p.call_mapped(
            "refined-masks",
            T.refined_masks_batch_task,
            T.refined_masks_merge_task,
            svc,
            refined_masks_batches([r.name for r in inp.survey.images], PriorsConfig(), art, svc.batch_size),
            merge={"priors": art, "cfg": PriorsConfig()},
            survey=inp.survey,
            recon=inp.recon,
            bim=inp.bim,
            alignment=inp.alignment,
            priors=art,
            cfg=PriorsConfig(),
            run=inp.run,
            stage="coarse",
        )
        return {
            "summary": art.summary,
            "stage": p.stages["m0-and-depth"],
            "batches": batches,
            "refined": refined.summary,
            "refined_stage": p.stages["refined-masks"],
        }

    return mapped


@pytest.mark.usefixtures("prefect_harness")
def test_mapped_priors_stages_on_a_two_worker_dask_cluster_equal_the_sequential_ones(
    survey_dir, tmp_path
) -> None:
    from distributed import Client, LocalCluster, get_task_stream

    from bim_align.priors.stage import run_m0_and_depth, run_refined_masks

    seq = run_folder_from_survey(survey_dir, tmp_path / "sequential", seed=0)
    art = run_m0_and_depth(seq.survey, seq.recon, seq.dense, seq.building, PriorsConfig(), seq.run)
    assert art.summary["computed"] == {"M0": N_IMAGES, "depth": N_IMAGES}
    refined = run_refined_masks(seq.survey, seq.recon, seq.bim, seq.alignment, art, PriorsConfig(), seq.run)
    assert refined.summary["masks_computed"] == N_IMAGES and refined.summary["m3_source"] == "evidence_M0"

    flow_fn = _mapped_flow()
    with (
        LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster,
        Client(cluster) as client,
    ):
        service = {"task_runner": "dask", "dask_address": cluster.scheduler_address, "batch_size": 2}
        with get_task_stream(client) as stream:
            r = flow_fn(str(tmp_path / "dask"), str(survey_dir), service)
        workers = {t["worker"] for t in stream.data}
        pids = set(client.run(lambda: __import__("os").getpid()).values())

    assert [len(b) for b in r["batches"]] == [2, 2, 2]
    assert [n for b in r["batches"] for n in b] == [rec.name for rec in seq.survey.images]
    assert r["stage"]["status"] == "ok"
    assert r["stage"]["summary"]["mapped"] == {"runner": "dask", "batches": 3, "cached_batches": 0}
    assert r["summary"]["computed"] == {"M0": N_IMAGES, "depth": N_IMAGES}
    assert len(workers) == 2 and len(pids) == 2  # the three batches were spread over both worker processes
    seq_files, dask_files = _outputs(seq.run.root), _outputs(tmp_path / "dask")
    assert sorted(seq_files) == sorted(dask_files) and len(seq_files) == 5 * N_IMAGES + 2
    assert all(seq_files[k] == dask_files[k] for k in seq_files), [
        k for k in seq_files if seq_files[k] != dask_files[k]
    ]
    assert r["summary"]["masks_sha256"] == art.summary["masks_sha256"]
    assert r["summary"]["depth_sha256"] == art.summary["depth_sha256"]
    assert r["refined_stage"]["summary"]["mapped"] == {"runner": "dask", "batches": 3, "cached_batches": 0}
    for k in ("masks_sha256", "mean_M1_fraction", "mean_M3_fraction", "median_m0_m1_iou", "masks_computed"):
        assert r["refined"][k] == refined.summary[k], k
    index = json.loads((tmp_path / "dask" / "priors" / "index.json").read_text())
    assert len(index) == 3 * N_IMAGES  # concurrent batches lost no entry of the shared index

    # again one batch after another (the default) and on a pool of two threads: every batch and the
    # merge come from the cache, whichever runner made them
    for threads in (1, 2):
        r2 = flow_fn(str(tmp_path / "dask"), str(survey_dir), {"thread_workers": threads, "batch_size": 2})
        assert r2["stage"]["status"] == "cached" and r2["refined_stage"]["status"] == "cached", r2["stage"]
        assert r2["stage"]["summary"]["mapped"] == {"runner": "thread", "batches": 3, "cached_batches": 3}
    assert np.array_equal(
        np.load(tmp_path / "dask" / "priors" / "depth" / f"{Path(r['batches'][0][0]).stem}.npy"),
        np.load(seq.run.root / "priors" / "depth" / f"{Path(r['batches'][0][0]).stem}.npy"),
    )


def test_image_batches_keep_order_and_are_never_empty() -> None:
    assert image_batches(["a", "b", "c", "d", "e"], 2) == [["a", "b"], ["c", "d"], ["e"]]
    assert image_batches(["a"], 8) == [["a"]]
    assert image_batches([], 4) == [[]]
    with pytest.raises(ValueError):
        image_batches(["a"], 0)


def test_task_runner_follows_the_service_config(monkeypatch) -> None:
    from prefect.task_runners import ThreadPoolTaskRunner
    from prefect_dask import DaskTaskRunner

    import tasks.local_api
    from bim_align.errors import InputError
    from tasks.runners import make_task_runner

    monkeypatch.setattr(tasks.local_api, "ephemeral_api_url", lambda: None)  # a configured server
    thread = make_task_runner(ServiceConfig(thread_workers=3))
    assert isinstance(thread, ThreadPoolTaskRunner) and thread._max_workers == 3
    remote = make_task_runner(ServiceConfig(task_runner="dask", dask_address="tcp://dask-scheduler:8786"))
    assert isinstance(remote, DaskTaskRunner) and remote.address == "tcp://dask-scheduler:8786"
    local = make_task_runner(ServiceConfig(task_runner="dask", dask_workers=3))
    assert (
        local.address is None and local.cluster_kwargs["n_workers"] == 3 and "env" not in local.cluster_kwargs
    )
    # the ephemeral API: local worker processes are pointed at it; a remote cluster cannot reach it
    monkeypatch.setattr(tasks.local_api, "ephemeral_api_url", lambda: "http://127.0.0.1:8123/api")
    local = make_task_runner(ServiceConfig(task_runner="dask"))
    assert local.cluster_kwargs["env"] == {"PREFECT_API_URL": "http://127.0.0.1:8123/api"}
    with pytest.raises(InputError, match="ephemeral API"):
        make_task_runner(ServiceConfig(task_runner="dask", dask_address="tcp://dask-scheduler:8786"))
