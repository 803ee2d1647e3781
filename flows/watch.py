"""The upload watcher: a watchdog observer that emits a Prefect event when a survey folder is complete.

Prefect has no file watcher of its own: this process watches every site's survey root, and when
a survey sub-folder is complete (a ``.complete`` marker, or, with a warning, nothing in it changed
for the registry's ``quiet_s``) it calls ``on_complete`` once per version of the upload - by default
``emit_survey_complete``, whose event a ``DeploymentEventTrigger`` (flows/serve.py) turns into a
run of the site-survey flow. An upload that changes after it was processed is reported again (the
flow processes it as a new version); one a live run holds is re-checked until that run ends.

Safe by default: only image and MCAP files under the root count; symlinks, paths escaping the
root and other file types are refused and logged; the watcher only reads (it never deletes,
moves or writes a user's upload).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Self

from watchdog.events import FileSystemEvent, FileSystemEventHandler
from watchdog.observers import Observer

from bim_align.sites import SiteRegistry, SurveyState, classify_upload, plan_survey, survey_state

SURVEY_EVENT = "bim-align.survey.complete"
log = logging.getLogger("bim_align.watch")

OnComplete = Callable[[str, SurveyState], Any]


def survey_resource(site: str, survey: str) -> dict[str, str]:
    return {
        "prefect.resource.id": f"bim-align.survey.{site}.{survey}",
        "prefect.resource.name": f"{site}/{survey}",
        "bim-align.site": site,
        "bim-align.survey": survey,
    }


def emit_survey_complete(site: str, state: SurveyState) -> Any:
    """Emit the Prefect event that starts the site-survey deployment (returns the Event, or None)."""
    from prefect.events import emit_event

    return emit_event(
        event=SURVEY_EVENT,
        resource=survey_resource(site, state.name),
        payload={
            "site": site,
            "survey": state.name,
            "path": state.path,
            "reason": state.reason,
            "completeness": state.completeness,
            "files": len(state.accepted),
            "refused": state.refused,
        },
    )


class _Handler(FileSystemEventHandler):
    def __init__(self, watcher: UploadWatcher, site: str, root: Path):
        self.watcher, self.site, self.root = watcher, site, root

    def on_any_event(self, event: FileSystemEvent) -> None:
        for p in {event.src_path, getattr(event, "dest_path", "") or ""} - {""}:
            self.watcher._touch(self.site, self.root, Path(str(p)))


class UploadWatcher:
    """Watch every site's survey root; call ``on_complete(site, state)`` once per complete upload version."""

    def __init__(
        self,
        registry: SiteRegistry,
        on_complete: OnComplete = emit_survey_complete,
        quiet_s: float | None = None,
        poll_s: float = 1.0,
    ):
        self.registry = registry
        self.on_complete = on_complete
        self.quiet_s = registry.quiet_s if quiet_s is None else quiet_s
        self.poll_s = poll_s
        self.refused: dict[str, str] = {}
        """Path -> why it was refused (each logged once)."""
        self.emitted: list[tuple[str, str]] = []
        """(site, survey) in the order on_complete was called."""
        self._emitted_upload: dict[tuple[str, str], str] = {}
        """(site, survey) -> fingerprint of the upload last reported (not reported twice)."""
        self._dirty: dict[tuple[str, str], Path] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._observer: Any = None
        self._thread: threading.Thread | None = None

    # events -> candidate surveys
    def _touch(self, site: str, root: Path, path: Path) -> None:
        root_abs = Path(root).absolute()
        try:
            rel = path.absolute().relative_to(root_abs)
        except ValueError:
            self._refuse(path, f"path escapes the upload root {root_abs}")
            return
        if not rel.parts:
            return
        survey_dir = root_abs / rel.parts[0]
        if len(rel.parts) > 1:
            why = classify_upload(root_abs, path)
            if why is not None and not path.name.startswith("."):
                self._refuse(path, why)
        with self._lock:
            self._dirty[(site, rel.parts[0])] = survey_dir

    def _refuse(self, path: Path, why: str) -> None:
        key = str(path)
        if key not in self.refused:
            self.refused[key] = why
            log.warning("upload watcher: refusing %s: %s", path, why)

    def scan(self) -> None:
        """Mark every existing survey folder as a candidate (surveys uploaded while not watching)."""
        for sid, site in self.registry.sites.items():
            root = site.survey_root
            if root.is_dir():
                for p in root.iterdir():
                    if not p.name.startswith("."):
                        self._touch(sid, root, p)

    def check(self, now: float | None = None) -> list[tuple[str, str]]:
        """Evaluate candidate surveys once; returns those for which on_complete was called now."""
        with self._lock:
            candidates = list(self._dirty.items())
        fired = []
        for (sid, name), survey_dir in candidates:
            site = self.registry.sites[sid]
            state = survey_state(survey_dir, site.survey_root, self.quiet_s, now)
            if state.reason.startswith("survey folder refused"):
                self._refuse(survey_dir, state.reason)
                with self._lock:
                    self._dirty.pop((sid, name), None)
                continue
            for fname, why in state.refused.items():
                self._refuse(survey_dir / fname, why)
            if not state.complete:
                continue
            plan = plan_survey(self.registry, sid, state, now)
            if plan.action == "busy":
                continue  # stays a candidate: looked at again once the live run is done
            with self._lock:
                self._dirty.pop((sid, name), None)
            if plan.action != "process" or self._emitted_upload.get((sid, name)) == plan.upload:
                if plan.action == "conflict":
                    self._refuse(survey_dir, plan.reason)
                continue
            self._emitted_upload[(sid, name)] = plan.upload
            self.emitted.append((sid, name))
            fired.append((sid, name))
            log_fn = log.warning if state.completeness == "quiet_time" else log.info
            log_fn(
                "upload watcher: survey %s/%s complete, version %d (%s)",
                sid,
                name,
                plan.version,
                state.reason,
            )
            try:
                self.on_complete(sid, state)
            except Exception:  # a failed emit must not kill the watcher; the nightly sweep catches up
                log.exception("upload watcher: on_complete failed for %s/%s", sid, name)
        return fired

    # lifecycle
    def start(self) -> UploadWatcher:
        self._observer = Observer()
        for sid, site in self.registry.sites.items():
            site.survey_root.mkdir(parents=True, exist_ok=True)
            self._observer.schedule(
                _Handler(self, sid, site.survey_root), str(site.survey_root), recursive=True
            )
        self._observer.start()
        self.scan()
        self._thread = threading.Thread(target=self._loop, name="bim-align-upload-watcher", daemon=True)
        self._thread.start()
        return self

    def _loop(self) -> None:
        while not self._stop.wait(self.poll_s):
            try:
                self.check()
            except Exception:
                log.exception("upload watcher: check failed")

    def stop(self) -> None:
        self._stop.set()
        if self._observer is not None:
            self._observer.stop()
            self._observer.join(5)
        if self._thread is not None:
            self._thread.join(5)

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def watch(sites_file: str, quiet_s: float | None = None) -> None:
    """Run the watcher in the foreground (``python -m flows.watch sites.yaml``), emitting Prefect events."""
    from bim_align.sites import load_registry

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    w = UploadWatcher(load_registry(sites_file), quiet_s=quiet_s).start()
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        w.stop()


if __name__ == "__main__":  # pragma: no cover
    import sys

    watch(sys.argv[1] if len(sys.argv) > 1 else "sites.yaml")
