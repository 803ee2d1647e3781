"""``bim-align serve``: the nightly and upload-triggered deployments, served from this process.

* ``bim-align-nightly/nightly``: a cron schedule (registry ``nightly_cron``) that processes every
  complete, not-yet-processed survey of every site.
* ``bim-align-site-survey/on-upload``: started by a ``DeploymentEventTrigger`` on the watcher's
  ``bim-align.survey.complete`` event, with the site and survey taken from the event.
* the upload watcher (flows/watch.py) runs in a background thread unless ``watch=False``.

Schedules and triggers are evaluated by a Prefect server, so this needs ``PREFECT_API_URL``
(``prefect server start --host 127.0.0.1``); see docs/SERVICE.md.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from prefect.events import DeploymentEventTrigger

from bim_align.errors import InputError
from bim_align.sites import SiteRegistry, load_registry
from flows.watch import SURVEY_EVENT, UploadWatcher

# Anything this process might listen on stays on loopback unless the user says otherwise.
os.environ.setdefault("PREFECT_RUNNER_SERVER_HOST", "127.0.0.1")


def survey_trigger() -> DeploymentEventTrigger:
    """Start the site-survey deployment once per ``bim-align.survey.complete`` event."""
    return DeploymentEventTrigger(
        name="survey-upload-complete",
        description="a survey folder finished uploading (watcher event)",
        expect={SURVEY_EVENT},
        match={"prefect.resource.id": "bim-align.survey.*"},
        # one flow run per event and per survey: the watcher emits once, the flow claims the survey
        for_each={"prefect.resource.id"},
        parameters={"site": "{{ event.payload.site }}", "survey": "{{ event.payload.survey }}"},
    )


def build_deployments(registry: SiteRegistry) -> list[Any]:
    """The two deployments, with their schedule and trigger, for ``prefect.serve``."""
    from flows.site import nightly_flow, site_survey_flow

    sites_file = str(registry.path)
    tags = ["bim-align"] + [f"site:{s}" for s in sorted(registry.sites)]
    nightly = nightly_flow.to_deployment(
        name="nightly",
        cron=registry.nightly_cron,
        parameters={"sites_file": sites_file},
        tags=tags,
        description="process every complete, not-yet-processed survey of every site",
        concurrency_limit=1,
    )
    upload = site_survey_flow.to_deployment(
        name="on-upload",
        triggers=[survey_trigger()],
        parameters={"sites_file": sites_file},
        tags=tags,
        description="process one survey as soon as its upload is complete",
    )
    return [nightly, upload]


def serve(sites_file: str | Path = "sites.yaml", watch: bool = True) -> None:
    """Serve the deployments (blocking); with ``watch``, also run the upload watcher."""
    from prefect import serve as prefect_serve
    from prefect.settings import get_current_settings

    registry = load_registry(sites_file)
    if not (os.environ.get("PREFECT_API_URL") or get_current_settings().api.url):
        raise InputError(
            "bim-align serve needs a Prefect server for its schedule and upload trigger: run "
            "`prefect server start --host 127.0.0.1` and `export PREFECT_API_URL=http://127.0.0.1:4200/api`"
        )
    watcher = UploadWatcher(registry).start() if watch else None
    try:
        prefect_serve(*build_deployments(registry))
    finally:
        if watcher is not None:
            watcher.stop()
