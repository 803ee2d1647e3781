# BIM-Align service: Prefect server on PostgreSQL, a CPU worker, the upload watcher (and an optional GPU worker).
#
#   export POSTGRES_PASSWORD=$(openssl rand -hex 16)
#   export PREFECT_API_AUTH_STRING="admin:$(openssl rand -hex 16)"   # never commit these
#   export BIM_ALIGN_DATA=/srv/bim-align                             # holds sites.yaml, uploads/, runs/
#   docker compose -f docker/compose.yaml up -d
#   open http://127.0.0.1:4200     (login with the auth string)
#
# Every published port is bound to 127.0.0.1; put a TLS reverse proxy in front to expose the UI.
name: bim-align

x-prefect-client: &prefect-client
  PREFECT_API_URL: http://server:4200/api
  PREFECT_API_AUTH_STRING: ${PREFECT_API_AUTH_STRING:?set PREFECT_API_AUTH_STRING (user:password)}
  PREFECT_SERVER_ANALYTICS_ENABLED: "false"
  DO_NOT_TRACK: "1"
  BIM_ALIGN_SITES: /data/sites.yaml
  BIM_ALIGN_HOME: /opt/bim-align

services:
  postgres:
    image: postgres:16-alpine
    restart: unless-stopped
    environment:
      POSTGRES_USER: prefect
      POSTGRES_DB: prefect
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U prefect -d prefect"]
      interval: 5s
      retries: 20
    # no published port: only the server reaches it, on the compose network

  server:
    image: prefecthq/prefect:3-python3.11
    restart: unless-stopped
    command: prefect server start --host 0.0.0.0 --port 4200   # inside the container; published on loopback below
    environment:
      PREFECT_API_DATABASE_CONNECTION_URL: postgresql+asyncpg://prefect:${POSTGRES_PASSWORD}@postgres:5432/prefect
      PREFECT_SERVER_API_AUTH_STRING: ${PREFECT_API_AUTH_STRING:?set PREFECT_API_AUTH_STRING (user:password)}
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
      PREFECT_UI_API_URL: http://127.0.0.1:4200/api
    ports:
      - "127.0.0.1:4200:4200"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:4200/api/health')"]
      interval: 10s
      retries: 30

  # Registers the deployments (nightly cron + upload trigger) and creates the work pools, then exits.
  deploy:
    build: { context: .., dockerfile: docker/Dockerfile.cpu }
    image: bim-align:cpu
    environment: *prefect-client
    command: >
      sh -c "prefect work-pool create bim-align-cpu --type process --overwrite &&
             prefect work-pool create bim-align-gpu --type process --overwrite &&
             prefect work-pool set-concurrency-limit bim-align-gpu 1 &&
             cd /opt/bim-align && prefect deploy --all --no-prompt --prefect-file deployments/prefect.yaml"
    volumes:
      - ${BIM_ALIGN_DATA:?set BIM_ALIGN_DATA}:/data
    depends_on:
      server:
        condition: service_healthy
    restart: "no"

  worker:
    image: bim-align:cpu
    restart: unless-stopped
    environment: *prefect-client
    command: prefect worker start --pool bim-align-cpu --limit 1
    volumes:
      - ${BIM_ALIGN_DATA:?set BIM_ALIGN_DATA}/uploads:/data/uploads:ro
      - ${BIM_ALIGN_DATA:?set BIM_ALIGN_DATA}/runs:/data/runs
      - ${BIM_ALIGN_DATA:?set BIM_ALIGN_DATA}/sites.yaml:/data/sites.yaml:ro
      - ${BIM_ALIGN_DATA:?set BIM_ALIGN_DATA}/models:/data/models:ro
    depends_on:
      deploy:
        condition: service_completed_successfully

  watcher:
    image: bim-align:cpu
    restart: unless-stopped
    environment: *prefect-client
    command: python -m flows.watch /data/sites.yaml
    working_dir: /opt/bim-align
    volumes:
      - ${BIM_ALIGN_DATA:?set BIM_ALIGN_DATA}/uploads:/data/uploads:ro   # the watcher only reads uploads
      - ${BIM_ALIGN_DATA:?set BIM_ALIGN_DATA}/runs:/data/runs:ro
      - ${BIM_ALIGN_DATA:?set BIM_ALIGN_DATA}/sites.yaml:/data/sites.yaml:ro
    depends_on:
      server:
        condition: service_healthy

  gpu-worker:
    profiles: [gpu]   # docker compose --profile gpu up -d
    build: { context: .., dockerfile: docker/Dockerfile.cuda }
    image: bim-align:cuda
    restart: unless-stopped
    environment: *prefect-client
    command: prefect worker start --pool bim-align-gpu --limit 1
    volumes:
      - ${BIM_ALIGN_DATA:?set BIM_ALIGN_DATA}/uploads:/data/uploads:ro
      - ${BIM_ALIGN_DATA:?set BIM_ALIGN_DATA}/runs:/data/runs
      - ${BIM_ALIGN_DATA:?set BIM_ALIGN_DATA}/sites.yaml:/data/sites.yaml:ro
      - ${BIM_ALIGN_DATA:?set BIM_ALIGN_DATA}/models:/data/models:ro
    deploy:
      resources:
        reservations:
          devices: [{ driver: nvidia, count: 1, capabilities: [gpu] }]
    depends_on:
      deploy:
        condition: service_completed_successfully

  # A Dask cluster for the per-image stages (docs/SCALING.md): docker compose --profile dask up -d, and
  # in the site's config file: service: {task_runner: dask, dask_address: "tcp://dask-scheduler:8786"}.
  # Workers see the uploads and runs at the same paths as the flow's worker (the batches write there).
  dask-scheduler:
    profiles: [dask]
    image: bim-align:cpu
    restart: unless-stopped
    command: dask scheduler --host 0.0.0.0 --port 8786 --dashboard-address 127.0.0.1:8787
    # no published port: only the workers and the flow's worker reach it, on the compose network

  dask-worker:
    profiles: [dask]
    image: bim-align:cpu
    restart: unless-stopped
    environment: *prefect-client
    working_dir: /opt/bim-align
    command: dask worker tcp://dask-scheduler:8786 --nworkers 1 --nthreads 1 --memory-limit 6GiB
    deploy:
      replicas: 2   # docker compose --profile dask up -d --scale dask-worker=N
    volumes:
      - ${BIM_ALIGN_DATA:?set BIM_ALIGN_DATA}/uploads:/data/uploads:ro
      - ${BIM_ALIGN_DATA:?set BIM_ALIGN_DATA}/runs:/data/runs
      - ${BIM_ALIGN_DATA:?set BIM_ALIGN_DATA}/models:/data/models:ro
    depends_on:
      - dask-scheduler

volumes:
  pgdata:
