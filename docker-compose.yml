# mollsvc in production: the API, job workers, PostgreSQL and Redis (README: Deployment).
#
#   cp deploy/mollsvc.env.example deploy/mollsvc.env      # then set the tokens and password
#   docker compose --env-file deploy/mollsvc.env up -d --build
#   docker compose --env-file deploy/mollsvc.env up -d --scale worker=4   # more workers
#
# Required variables (the file does not resolve without them): MOLLSVC_TOKENS, a JSON object
# mapping bearer token -> {"role": "admin"|"analyst"|"vehicle", "mission": optional}, and
# POSTGRES_PASSWORD (URL-safe characters: it is put into the database URL).
#
# zenoh router: set COMPOSE_PROFILES=zenoh and MOLLSVC_ZENOH=true (env file or shell);
# the API then connects to the router as a peer and vehicles connect to port 7447.

name: mollsvc

# What the API and every worker share: one image, the data volume, the database, the queue.
x-mollsvc: &mollsvc
  image: ${MOLLSVC_IMAGE:-mollsvc:latest}
  build: .
  init: true
  restart: unless-stopped
  volumes:
    - mollsvc-data:/data
  depends_on:
    postgres:
      condition: service_healthy
    redis:
      condition: service_healthy

x-mollsvc-env: &mollsvc-env
  MOLLSVC_DATA_DIR: /data
  MOLLSVC_DATABASE_URL: postgresql://mollsvc:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD (see deploy/mollsvc.env.example)}@postgres:5432/mollsvc
  MOLLSVC_QUEUE_URL: redis://redis:6379/0

services:
  # The HTTP API (mollsvc serve), published on MOLLSVC_HTTP_PORT (8000). It queues jobs
  # in Redis and runs none itself: the workers consume them.
  api:
    <<: *mollsvc
    command: ["mollsvc", "serve"]
    environment:
      <<: *mollsvc-env
      MOLLSVC_HOST: 0.0.0.0
      MOLLSVC_PORT: "8000"
      MOLLSVC_TOKENS: ${MOLLSVC_TOKENS:?set MOLLSVC_TOKENS to a JSON object of bearer tokens (see deploy/mollsvc.env.example)}
      MOLLSVC_EMBEDDED_WORKER: "false"
      MOLLSVC_REGISTER_SAMPLE: ${MOLLSVC_REGISTER_SAMPLE:-false}
      MOLLSVC_ZENOH: ${MOLLSVC_ZENOH:-false}
      MOLLSVC_ZENOH_CONNECT: '["tcp/zenohd:7447"]'
    ports:
      - "${MOLLSVC_HTTP_PORT:-8000}:8000"
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 60s

  # Job workers (mollsvc worker): scene ingest, exports, feature selection. Scale with
  # --scale worker=N; each runs MOLLSVC_WORKER_THREADS (1) tasks at once. On stop, SIGINT
  # lets running tasks finish; one cut off is queued again when its lease expires.
  worker:
    <<: *mollsvc
    command: ["mollsvc", "worker", "--threads", "${MOLLSVC_WORKER_THREADS:-1}"]
    environment:
      <<: *mollsvc-env
    stop_signal: SIGINT
    stop_grace_period: 60s
    healthcheck:
      test: ["CMD", "mollsvc", "worker", "--healthcheck"]
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 30s

  # Missions, ledgers and job records. Only reachable inside the compose network.
  postgres:
    image: postgres:16  # (18 moved the data directory: change the volume target with it)
    restart: unless-stopped
    environment:
      POSTGRES_USER: mollsvc
      POSTGRES_DB: mollsvc
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD (see deploy/mollsvc.env.example)}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      # over TCP: the image's first-start init server listens on the socket only
      test: ["CMD", "pg_isready", "-h", "127.0.0.1", "-U", "mollsvc", "-d", "mollsvc"]
      interval: 5s
      timeout: 5s
      retries: 10
      start_period: 30s

  # The job queue (Huey). Append-only file on: queued jobs survive a restart.
  redis:
    image: redis:7
    restart: unless-stopped
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10

  # Optional zenoh router (profile "zenoh"): vehicles connect to tcp/<host>:7447.
  zenohd:
    profiles: [zenoh]
    image: eclipse/zenoh:${ZENOH_VERSION:-1.10.2}
    init: true
    restart: unless-stopped
    command: ["-c", "/etc/zenoh/zenohd.json5"]
    volumes:
      - ./deploy/zenohd.json5:/etc/zenoh/zenohd.json5:ro
    ports:
      - "${ZENOH_PORT:-7447}:7447"

volumes:
  mollsvc-data:
  postgres-data:
  redis-data:
