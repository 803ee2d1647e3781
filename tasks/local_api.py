"""Prefect's ephemeral API server, bound to the process that started it.

With no server configured, the first Prefect client call starts ``SubprocessASGIServer()`` (one
instance per port, ``None`` meaning "any free port"): uvicorn in a child process that is stopped
only by an ``atexit`` hook, so a ``kill -9`` of the run leaves it running for good. Putting a
``ParentBoundASGIServer`` into that slot before any client asks for it makes every Prefect
component (the flow engine, the events and logs workers) use one server that watches its parent
and exits within about a second of it dying. The server still starts lazily, exactly when Prefect
would have started its own.
"""

from __future__ import annotations

import os
import subprocess
from typing import Any

import prefect
from prefect.server.api.server import SubprocessASGIServer
from prefect.settings import get_current_settings

from tasks.runtime import parent_bound_command


class ParentBoundASGIServer(SubprocessASGIServer):
    """Prefect's ephemeral API server, started under ``tasks.runtime.PARENT_WATCH``."""

    def _run_uvicorn_command(self) -> subprocess.Popen[Any]:
        # The same server Prefect starts (its UI off, marked ephemeral, this process's settings).
        env = {
            **os.environ,
            "PREFECT_UI_ENABLED": "0",
            "PREFECT__SERVER_EPHEMERAL": "1",
            "PREFECT__SERVER_FINAL": "1",
            **get_current_settings().to_environment_variables(exclude_unset=True),
        }
        cmd = parent_bound_command(
            "uvicorn",
            "--app-dir",
            str(prefect.__module_path__.parent),
            "--factory",
            "prefect.server.api.server:create_app",
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--log-level",
            "error",
            "--lifespan",
            "on",
        )
        return subprocess.Popen(cmd, env=env)


def bind_ephemeral_api_to_parent() -> bool:
    """Make Prefect's ephemeral API (when it is used) die with this process. Idempotent.

    Returns False when a server Prefect started itself is already running in this process (it is
    left alone), True otherwise. Does nothing visible with a configured ``PREFECT_API_URL``: no
    ephemeral server is started then.
    """
    current = SubprocessASGIServer._instances.get(None)
    if isinstance(current, ParentBoundASGIServer):
        return True
    if current is not None and current.running:
        return False
    SubprocessASGIServer._instances.pop(None, None)
    ParentBoundASGIServer()  # registers itself as the instance for "any port"
    return True


def ephemeral_api_url() -> str | None:
    """The URL of this process's running ephemeral API, None when a server is configured or none runs.

    Other processes of the same run (a local Dask cluster's workers) are given it, so their task runs
    report to this API instead of each starting an ephemeral server of its own."""
    if get_current_settings().api.url:
        return None
    current = SubprocessASGIServer._instances.get(None)
    return current.api_url if current is not None and current.running else None
