# The scaled-out deployment: API, Dask scheduler, two Dask workers, PostgreSQL.
# The API and the workers share the data volume (blobs, uploads) at the same path.
#
#   cp docker/matacq.env.example docker/matacq.env   # then set MATACQ_ADMIN_TOKEN in it
#   docker compose -f docker/compose.yaml up -d
#   docker compose -f docker/compose.yaml ps         # every service reports (healthy)
#
# Health: the API answers GET /healthz (database, blob store, free space, executor; 503 when
# one is in error; a nearly full disk is "degraded" and still 200: a restart frees nothing). The scheduler and the workers serve no API; their check is Dask's own HTTP /health
# (the scheduler on 8787, each worker on 8789, inside the container only; --no-dashboard
# turns off the Bokeh dashboard, not these routes).
name: matacq

x-matacq-env: &matacq-env
  MATACQ_DATA_DIR: /data
  MATACQ_DATABASE_URL: postgresql+psycopg://matacq:matacq@db:5432/matacq
  MATACQ_DASK_SCHEDULER: tcp://scheduler:8786

x-check: &check
  interval: 10s
  timeout: 5s
  retries: 3

services:
  db:
    image: postgres:15
    restart: unless-stopped
    environment:
      POSTGRES_USER: matacq
      POSTGRES_PASSWORD: matacq
      POSTGRES_DB: matacq
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "matacq"]
      interval: 5s
      retries: 10

  scheduler:
    build: { context: .., dockerfile: docker/Dockerfile }
    restart: unless-stopped
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard",
              "--dashboard-address", ":8787"]
    environment:
      DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES: "0"
    healthcheck:
      <<: *check
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8787/health', timeout=4)"]
      start_period: 30s

  worker1: &worker
    build: { context: .., dockerfile: docker/Dockerfile }
    restart: unless-stopped
    command: ["dask", "worker", "tcp://scheduler:8786", "--nthreads", "1", "--no-dashboard",
              "--dashboard-address", ":8789"]
    environment: *matacq-env
    volumes:
      - data:/data
    depends_on:
      scheduler: { condition: service_healthy }
    healthcheck:
      <<: *check
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8789/health', timeout=4)"]
      start_period: 60s

  worker2: *worker

  api:
    build: { context: .., dockerfile: docker/Dockerfile }
    restart: unless-stopped
    command: ["matacq", "serve"]
    environment:
      <<: *matacq-env
      MATACQ_HOST: 0.0.0.0
    # secrets (MATACQ_ADMIN_TOKEN): copy matacq.env.example to matacq.env, beside this file
    env_file: matacq.env
    ports:
      - "8000:8000"
    volumes:
      - data:/data
    depends_on:
      db: { condition: service_healthy }
      scheduler: { condition: service_healthy }
    healthcheck:
      <<: *check
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
      start_period: 60s

volumes:
  data:
  pgdata:
