"""Moved to ``helpers.prefect_harness`` (the fixture itself now comes from conftest.py); kept for imports
that still name this module."""

from helpers.prefect_harness import flow_runs, prefect_harness, read_artifacts  # noqa: F401
