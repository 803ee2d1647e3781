# Prefect 3 deployments of BIM-Align for a work pool (`prefect deploy --all` from the repository root).
# `bim-align serve` (flows/serve.py) serves the same two deployments from one process instead.
#
#   prefect server start --host 127.0.0.1            # or the compose file in docker/
#   export PREFECT_API_URL=http://127.0.0.1:4200/api
#   prefect work-pool create bim-align-cpu --type process
#   prefect work-pool create bim-align-gpu --type process && prefect work-pool set-concurrency-limit bim-align-gpu 1
#   prefect deploy --all --prefect-file deployments/prefect.yaml
#   prefect worker start --pool bim-align-cpu
#   python -m flows.watch /data/sites.yaml           # the upload watcher (emits the trigger's event)
name: bim-align
prefect-version: 3.9.4

# Code is run from the image or checkout the worker starts in (no pull from a remote).
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $BIM_ALIGN_HOME }}"          # e.g. /opt/bim-align (the image's checkout)

definitions:
  sites_file: &sites_file "{{ $BIM_ALIGN_SITES }}"  # e.g. /data/sites.yaml (the site registry)

deployments:
  - name: nightly
    description: Fan every complete, not-yet-processed survey out as a run of bim-align-site-survey/on-upload.
    entrypoint: flows/site.py:nightly_flow
    parameters:
      sites_file: *sites_file
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC
        active: true
    concurrency_limit: 1
    tags: [bim-align, nightly]
    work_pool:
      name: bim-align-cpu

  - name: on-upload
    description: Process one survey as soon as the watcher reports its upload complete.
    entrypoint: flows/site.py:site_survey_flow
    parameters:
      sites_file: *sites_file
    triggers:
      - type: event
        name: survey-upload-complete
        enabled: true
        match:
          prefect.resource.id: bim-align.survey.*
        expect:
          - bim-align.survey.complete
        for_each:
          - prefect.resource.id
        posture: Reactive
        threshold: 1
        within: 0
        parameters:
          site: "{{ event.payload.site }}"
          survey: "{{ event.payload.survey }}"
    tags: [bim-align, upload]
    work_pool:
      name: bim-align-cpu

  # One-off runs of the survey flow on the GPU pool (concurrency 1: one GPU per worker).
  - name: survey-gpu
    description: Align one survey on a GPU worker (gsplat rasterizer, COLMAP PatchMatch).
    entrypoint: flows/survey.py:survey_pipeline
    parameters:
      device: cuda
    tags: [bim-align, gpu]
    work_pool:
      name: bim-align-gpu
