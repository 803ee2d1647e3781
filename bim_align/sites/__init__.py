"""Sites and their repeated surveys: the registry, survey completeness, run folders, processed markers.

Pure library code (no Prefect): the service's flows, watcher and nightly schedule use it.

A registry file (YAML or JSON) maps a site id to its BIM file(s), config, and the folder its
surveys are uploaded to::

    runs_root: runs                 # run folders go to runs/<site>/<survey>/ (relative to this file)
    sites:
      tower-a:
        bim: [models/tower-a.ifc]
        config: configs/tower-a.yaml
        survey_root: uploads/tower-a  # each sub-folder is one survey (images and/or .mcap files)
        preset: default

A survey is *complete* when it holds a ``.complete`` marker, or (with a warning) when nothing in
its folder changed for ``quiet_s`` seconds. Each version of an upload is processed exactly once:
a run claims its run folder (``.claimed``, taken under an ``flock`` and kept alive by a heartbeat
process), writes ``.processed`` with the upload's fingerprint when it succeeds, and an upload that
changes after that is processed again as a new version in ``<survey>-v2``, ``<survey>-v3``, ...
Uploads are only read: nothing here deletes, moves or rewrites a user's files.

One module per concern: ``registry``, ``uploads``, ``fingerprints``, ``claims``, ``processed``,
``planning``, ``summary``; this package re-exports their public names.
"""

from bim_align.sites.claims import Claim, claim, claim_is_stale, release
from bim_align.sites.fingerprints import inputs_fingerprint, upload_files, upload_fingerprint
from bim_align.sites.planning import SurveyPlan, pending_surveys, plan_survey, version_dir
from bim_align.sites.processed import (
    failed_unchanged,
    mark_failed,
    mark_processed,
    processed_fingerprint,
    record_attempt,
)
from bim_align.sites.registry import (
    ATTEMPTS_MARKER,
    CLAIM_LOCK,
    CLAIM_MARKER,
    COMPLETE_MARKER,
    FAILED_MARKER,
    IDENTITY_MARKER,
    MCAP_SUFFIXES,
    PROCESSED_MARKER,
    Site,
    SiteRegistry,
    is_processed,
    load_registry,
    read_marker,
    run_identity,
    safe_name,
    slug,
)
from bim_align.sites.summary import (
    MAX_CHANGES_LISTED,
    SurveySummary,
    changes_table_rows,
    progress_table_rows,
    summarize_site,
    summary_markdown,
    write_site_summary,
)
from bim_align.sites.uploads import (
    ClaimLostError,
    SurveyState,
    UploadChangedError,
    classify_upload,
    list_surveys,
    stage_upload,
    survey_state,
)

__all__ = [
    "ATTEMPTS_MARKER",
    "CLAIM_LOCK",
    "CLAIM_MARKER",
    "COMPLETE_MARKER",
    "FAILED_MARKER",
    "IDENTITY_MARKER",
    "MAX_CHANGES_LISTED",
    "MCAP_SUFFIXES",
    "PROCESSED_MARKER",
    "Claim",
    "ClaimLostError",
    "Site",
    "SiteRegistry",
    "SurveyPlan",
    "SurveyState",
    "SurveySummary",
    "UploadChangedError",
    "changes_table_rows",
    "claim",
    "claim_is_stale",
    "classify_upload",
    "failed_unchanged",
    "inputs_fingerprint",
    "is_processed",
    "list_surveys",
    "load_registry",
    "mark_failed",
    "mark_processed",
    "pending_surveys",
    "plan_survey",
    "processed_fingerprint",
    "progress_table_rows",
    "read_marker",
    "record_attempt",
    "release",
    "run_identity",
    "safe_name",
    "slug",
    "stage_upload",
    "summarize_site",
    "summary_markdown",
    "survey_state",
    "upload_files",
    "upload_fingerprint",
    "version_dir",
    "write_site_summary",
]
