# The scaled-out deployment: API, Dask scheduler, two Dask workers, PostgreSQL.
# The API and the workers share the data volume (blobs, uploads) at the same path.
name: matacq

x-matacq-env: &matacq-env
  MATACQ_DATA_DIR: /data
  MATACQ_DATABASE_URL: postgresql+psycopg://matacq:matacq@db:5432/matacq
  MATACQ_DASK_SCHEDULER: tcp://scheduler:8786

services:
  db:
    image: postgres:15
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
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]
    environment:
      DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES: "0"

  worker1: &worker
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["dask", "worker", "tcp://scheduler:8786", "--nthreads", "1", "--no-dashboard"]
    environment: *matacq-env
    volumes:
      - data:/data
    depends_on: [scheduler]

  worker2: *worker

  api:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["matacq", "serve"]
    environment:
      <<: *matacq-env
      MATACQ_HOST: 0.0.0.0
    ports:
      - "8000:8000"
    volumes:
      - data:/data
    depends_on:
      db: { condition: service_healthy }
      scheduler: { condition: service_started }

volumes:
  data:
  pgdata:
