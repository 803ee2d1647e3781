# The deployments of prefect.yaml on a Kubernetes work pool: every flow run is a Kubernetes Job started
# from the CPU image (docker/Dockerfile.cpu, pushed to your registry); docs/SCALING.md has the steps.
#
#   prefect work-pool create bim-align-k8s --type kubernetes --base-job-template k8s-job-template.json
#   prefect deploy --all --prefect-file deployments/kubernetes.yaml
#   helm install bim-align-worker prefect/prefect-worker -f worker-values.yaml   # the pool's worker
#
# The site-survey deployment is what the nightly sweep fans out to (flows/site.py: one run per survey,
# `run_deployment(..., timeout=0)`), so N surveys become N Jobs that the cluster schedules.
name: bim-align
prefect-version: 3.9.4

# The image holds the code (/opt/bim-align): nothing is pulled at run time.
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: /opt/bim-align

definitions:
  sites_file: &sites_file /data/sites.yaml           # on the shared volume the job template mounts at /data
  job: &job
    image: "{{ $BIM_ALIGN_IMAGE }}"                 # e.g. registry.example.com/bim-align:cpu-0.1.0
    image_pull_policy: IfNotPresent
    namespace: bim-align
    env:
      BIM_ALIGN_SITES: /data/sites.yaml
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
      DO_NOT_TRACK: "1"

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
      name: bim-align-k8s
      job_variables: *job

  - name: on-upload
    description: Process one survey (started by the watcher's event, or by the nightly fan-out).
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
      name: bim-align-k8s
      job_variables: *job
