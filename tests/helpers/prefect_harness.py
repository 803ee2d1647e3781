"""One Prefect test harness per test session (it takes ~13 s to start): the ``prefect_harness`` fixture.

The harness runs a temporary API on a throwaway SQLite database; PREFECT_HOME and the retry
backoff are set first so nothing lands in $HOME and retried tasks do not sleep for long.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ["BIM_ALIGN_RETRY_BASE_S"] = "0.2"


_STATE: dict = {}


@pytest.fixture(scope="session")
def prefect_harness(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The session's Prefect harness, registered by conftest.py (a module that still imports it defines
    it again: the first definition used starts the harness, the others reuse it)."""
    owner = not _STATE
    if owner:
        home = tmp_path_factory.mktemp("prefect-home")
        os.environ["PREFECT_HOME"] = str(home)
        from prefect.testing.utilities import prefect_test_harness

        # the shared machine is loaded: give the temporary server time to come up
        cm = prefect_test_harness(server_startup_timeout=240)
        cm.__enter__()
        _STATE.update(cm=cm, home=home)
    try:
        yield _STATE["home"]
    finally:
        if owner:
            _STATE.pop("cm").__exit__(None, None, None)
            _STATE.clear()


def read_artifacts(key_prefix: str) -> list:
    """Artifacts whose key starts with ``key_prefix`` (latest versions and history)."""
    from prefect.client.orchestration import get_client

    with get_client(sync_client=True) as client:
        arts = client.read_artifacts(limit=200)
    return [a for a in arts if a.key and a.key.startswith(key_prefix)]


def flow_runs(flow_name: str) -> list:
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowFilter, FlowFilterName

    with get_client(sync_client=True) as client:
        return client.read_flow_runs(flow_filter=FlowFilter(name=FlowFilterName(any_=[flow_name])), limit=200)
