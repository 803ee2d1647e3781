"""The nightly sweep fans surveys out as runs of the site-survey deployment, or processes them in-process
when no deployment is registered (the survey pipeline itself is a stub here: this is about the fan-out)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from bim_align.sites import is_processed, load_registry


def _registry(tmp: Path) -> Path:
    (tmp / "bim.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    f = tmp / "sites.yaml"
    f.write_text("""
runs_root: runs
quiet_s: 3600
sites:
  tower-a: {bim: bim.obj, survey_root: uploads/tower-a, preset: quick, stop_after: survey}
  depot: {bim: bim.obj, survey_root: uploads/depot, preset: quick, stop_after: survey}
""")
    return f


def _upload(folder: Path, n: int = 3) -> None:
    folder.mkdir(parents=True)
    rng = np.random.default_rng(len(str(folder)))
    for i in range(n):
        cv2.imwrite(
            str(folder / f"IMG_{i:04d}.jpg"),
            cv2.resize(rng.integers(0, 255, (24, 32, 3), np.uint8), (64, 48)),
        )
    (folder / ".complete").touch()


@pytest.fixture
def stub_pipeline(monkeypatch) -> list[str]:
    """``survey_pipeline`` replaced by a stub that starts the run folder and returns at once."""
    import flows.site
    from bim_align.run_folder import RunFolder

    calls: list[str] = []

    def pipeline(**kw):
        calls.append(f"{kw['site']}/{Path(kw['out']).name}")
        RunFolder(kw["out"]).start({"seed": 0}, "cpu")
        return {"images": 3, "scale": 1.0}

    monkeypatch.setattr(flows.site, "survey_pipeline", pipeline)
    return calls


@pytest.mark.usefixtures("prefect_harness")
def test_nightly_without_a_deployment_processes_in_process(tmp_path, stub_pipeline) -> None:
    from flows.site import SURVEY_DEPLOYMENT, nightly_flow, registered_deployment

    sites = _registry(tmp_path)
    reg = load_registry(sites)
    _upload(reg.site("depot").survey_root / "d1")
    _upload(reg.site("tower-a").survey_root / "t1")
    assert registered_deployment(SURVEY_DEPLOYMENT) is None
    out = nightly_flow(sites_file=str(sites))
    assert sorted((r["site"], r["survey"], r["status"]) for r in out) == [
        ("depot", "d1", "processed"),
        ("tower-a", "t1", "processed"),
    ]
    assert sorted(stub_pipeline) == ["depot/d1", "tower-a/t1"]
    assert is_processed(reg.run_dir("depot", "d1")) and is_processed(reg.run_dir("tower-a", "t1"))


@pytest.mark.usefixtures("prefect_harness")
def test_nightly_submits_one_deployment_run_per_survey(tmp_path, stub_pipeline) -> None:
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import DeploymentFilter, DeploymentFilterId, FlowRunFilter

    from flows.site import SURVEY_DEPLOYMENT, nightly_flow, registered_deployment, site_survey_flow

    sites = _registry(tmp_path)
    reg = load_registry(sites)
    for site, survey in (("depot", "d1"), ("depot", "d2"), ("tower-a", "t1")):
        _upload(reg.site(site).survey_root / survey)
    # a deployment registered on the test's API, with no worker: its runs stay scheduled
    dep_id = site_survey_flow.to_deployment(
        name=SURVEY_DEPLOYMENT.split("/")[1], parameters={"sites_file": str(sites)}
    ).apply()
    try:
        assert registered_deployment(SURVEY_DEPLOYMENT).id == dep_id
        out = nightly_flow(sites_file=str(sites))
        with get_client(sync_client=True) as client:
            runs = client.read_flow_runs(
                deployment_filter=DeploymentFilter(id=DeploymentFilterId(any_=[dep_id]))
            )
            parents = {
                client.read_task_run(r.parent_task_run_id).flow_run_id for r in runs if r.parent_task_run_id
            }
    finally:
        with get_client(sync_client=True) as client:
            for r in client.read_flow_runs(
                flow_run_filter=FlowRunFilter(),
                deployment_filter=DeploymentFilter(id=DeploymentFilterId(any_=[dep_id])),
            ):
                client.delete_flow_run(r.id)
            client.delete_deployment(dep_id)  # the harness is shared: later nightly tests run in-process
    assert sorted((r["site"], r["survey"], r["status"]) for r in out) == [
        ("depot", "d1", "submitted"),
        ("depot", "d2", "submitted"),
        ("tower-a", "t1", "submitted"),
    ]
    assert stub_pipeline == []  # nothing ran here: the deployment's workers take the surveys
    assert {str(r.id) for r in runs} == {r["flow_run_id"] for r in out}
    assert sorted((r.parameters["site"], r.parameters["survey"]) for r in runs) == [
        ("depot", "d1"),
        ("depot", "d2"),
        ("tower-a", "t1"),
    ]
    assert all(r.parameters["sites_file"] == str(reg.path) and r.state.is_scheduled() for r in runs)
    assert len(parents) == 1  # children of the one nightly run in the UI
    assert not any(is_processed(reg.run_dir(s, n)) for s, n in (("depot", "d1"), ("tower-a", "t1")))
    # deleted again: the other nightly tests of this session run in-process
    assert registered_deployment(SURVEY_DEPLOYMENT) is None


def test_kubernetes_deployments_match_the_process_pool_ones() -> None:
    """deployments/kubernetes.yaml registers the same flows, parameters and trigger as prefect.yaml, on the
    Kubernetes pool with the image as a job variable; the nightly's fan-out target is one of them."""
    import yaml

    from flows.site import SURVEY_DEPLOYMENT, site_survey_flow

    root = Path(__file__).resolve().parents[1] / "deployments"
    proc = {d["name"]: d for d in yaml.safe_load((root / "prefect.yaml").read_text())["deployments"]}
    k8s = {d["name"]: d for d in yaml.safe_load((root / "kubernetes.yaml").read_text())["deployments"]}
    assert set(k8s) == {"nightly", "on-upload"} <= set(proc)
    for name, d in k8s.items():
        for field in ("entrypoint", "triggers", "schedules", "concurrency_limit"):
            assert d.get(field) == proc[name].get(field), (name, field)
        assert d["work_pool"]["name"] == "bim-align-k8s"
        assert d["work_pool"]["job_variables"]["image"] == "{{ $BIM_ALIGN_IMAGE }}"
    flow_name, dep_name = SURVEY_DEPLOYMENT.split("/")
    assert (
        k8s[dep_name]["entrypoint"] == "flows/site.py:site_survey_flow" and flow_name == site_survey_flow.name
    )
