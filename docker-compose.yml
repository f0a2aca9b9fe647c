# The grasp service on one Docker host: PostgreSQL, the API (several replicas possible), the
# simulation worker pool (scale with `docker compose up --scale sim-worker=N`) and the
# trainer. Every process needs only HGG_DATABASE_URL; to spread them over machines, run the
# same images elsewhere with the URL of this Postgres (README, "Scaling across machines").
#
#   HGG_DB_PASSWORD=... docker compose up -d --build   (required: no default password)
#   docker compose run --rm api python -m service token create --role admin
#   docker compose up -d --scale sim-worker=4 --scale api=2
name: hgg

x-database: &database
  HGG_DATABASE_URL: postgresql+psycopg://hgg:${HGG_DB_PASSWORD:?set HGG_DB_PASSWORD, the database password}@postgres:5432/hgg
  HGG_LOG_LEVEL: ${HGG_LOG_LEVEL:-info}

x-after-migration: &after-migration
  migrate:
    condition: service_completed_successfully

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: hgg
      POSTGRES_PASSWORD: ${HGG_DB_PASSWORD:?set HGG_DB_PASSWORD, the database password}
      POSTGRES_DB: hgg
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "hgg", "-d", "hgg"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  # One-shot: brings the schema to the newest revision before anything else starts, so that
  # API replicas never race each other's migrations.
  migrate:
    build:
      context: .
      target: api
    image: hgg-api
    command: ["python", "-m", "db.migrate", "upgrade"]
    environment:
      <<: *database
    depends_on:
      postgres:
        condition: service_healthy
    restart: "no"

  api:
    build:
      context: .
      target: api
    image: hgg-api
    command: ["python", "-m", "service"]
    environment:
      <<: *database
      HGG_HOST: 0.0.0.0
      HGG_PORT: "8000"
      HGG_BOOTSTRAP_DEMO: ${HGG_BOOTSTRAP_DEMO:-true}
      # Requests a second per token and API replica (0: no limit); README, "The API".
      HGG_RATE_LIMIT_PER_S: ${HGG_RATE_LIMIT_PER_S:-0}
    ports:
      # A range, so that `--scale api=N` replicas each get a host port.
      - "${HGG_API_PORTS:-8000-8003}:8000"
    depends_on: *after-migration
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"]
      interval: 10s
      timeout: 5s
      start_period: 60s
      retries: 3
    deploy:
      replicas: ${HGG_API_REPLICAS:-1}
    # SIGTERM lets requests in progress finish for HGG_SHUTDOWN_GRACE_S (10 s) first.
    stop_grace_period: 15s
    restart: unless-stopped

  sim-worker:
    build:
      context: .
      target: worker
    image: hgg-worker
    command: ["python", "-m", "sim_worker", "--workers", "${HGG_SIM_PROCESSES:-2}"]
    environment:
      <<: *database
      HGG_SIM_BATCH: ${HGG_SIM_BATCH:-8}
      HGG_SIM_LEASE_S: ${HGG_SIM_LEASE_S:-60}
      # Trial processes of a seeding job; left to the host's CPU count, every replica of
      # `--scale sim-worker=N` would start that many (README, "Workers and the trainer").
      HGG_SIM_SEED_PROCESSES: ${HGG_SIM_SEED_PROCESSES:-2}
      # The supervisor keeps its workers' status here; the health check reads it and fails
      # when the supervisor is gone or hangs, or a worker keeps dying at start.
      HGG_SIM_STATUS_FILE: /tmp/hgg-sim-pool.json
    depends_on: *after-migration
    healthcheck:
      test: ["CMD-SHELL", "python -m sim_worker health && python -m db.migrate check"]
      interval: 30s
      timeout: 20s
      start_period: 60s
      retries: 3
    # SIGTERM lets each worker finish its trial and release the rest of its claim.
    stop_signal: SIGTERM
    stop_grace_period: 60s
    restart: unless-stopped

  trainer:
    build:
      context: .
      target: worker
    image: hgg-worker
    command: ["python", "-m", "training", "worker"]
    environment:
      <<: *database
      HGG_TRAINER_LEASE_S: ${HGG_TRAINER_LEASE_S:-120}
    depends_on: *after-migration
    healthcheck:
      test: ["CMD", "python", "-m", "db.migrate", "check"]
      interval: 30s
      timeout: 20s
      start_period: 60s
      retries: 3
    stop_signal: SIGTERM
    stop_grace_period: 30s
    restart: unless-stopped

volumes:
  pgdata:
