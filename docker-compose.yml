# LGRL deployment: one planner service and N trainer workers that call it over HTTP.
#
#   cp .env.example .env              # keys, backend, tokens (never committed)
#   docker compose up --build -d planner
#   docker compose up --scale trainer=3   # three workers, one planner
#   open http://localhost:8000/ui         # the trace viewer
#
# With the local LLM (llama.cpp server + SmolLM2-135M, built from source in about 6 minutes):
#   LGRL_PLANNER_BACKEND=local docker compose --profile llm up --build -d llm planner
# Past one machine (profile `replicas`): Redis, Postgres and two planner replicas sharing them,
# and trainers that spread over both replicas (docs/deployment.md):
#   docker compose --profile replicas up -d redis postgres planner-a planner-b
#   docker compose --profile replicas up -d --scale trainer-replicas=3 trainer-replicas
#
# Values in ${...} are read by compose from .env (or the shell); see docs/deployment.md.
name: lgrl

services:
  planner:
    build:
      context: .
      dockerfile: services/planner/Dockerfile
    image: lgrl-planner:latest
    command: ["lgrl-planner", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
    env_file:
      - path: .env
        required: false
    environment:
      LGRL_PLANNER_BACKEND: ${LGRL_PLANNER_BACKEND:-rule}
      LGRL_PLANNER_LOCAL_BASE_URL: ${LGRL_PLANNER_LOCAL_BASE_URL:-http://llm:8081/v1}
    ports:
      - "${LGRL_PLANNER_PORT:-8000}:8000"
    volumes:
      - planner-data:/data
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4).status == 200 else 1)"]
      interval: 10s
      timeout: 5s
      start_period: 10s
      retries: 5
    restart: unless-stopped

  trainer:
    build:
      context: .
      dockerfile: services/trainer/Dockerfile
    image: lgrl-trainer:latest
    # A shell, so that each replica of `--scale trainer=N` writes to its own run dir, named by
    # its container hostname ($$ keeps the variable for the container's shell, not compose).
    # --resume: a restarted container (same hostname) continues its own run.
    command:
      - sh
      - -c
      - >-
        exec lgrl-trainer train
        --env ${LGRL_TRAIN_ENV:-KeyCorridorS3R1}
        --method ${LGRL_TRAIN_METHOD:-lgrl}
        --frames ${LGRL_TRAIN_FRAMES:-1000000}
        --planner-url http://planner:8000
        --run-dir /runs/$${HOSTNAME}
        --resume
    env_file:
      - path: .env
        required: false
    volumes:
      - trainer-runs:/runs
    depends_on:
      planner:
        condition: service_healthy
    restart: on-failure

  # The `local` backend's model server; only with `--profile llm` (its image builds llama.cpp).
  llm:
    profiles: ["llm"]
    build:
      context: .
      dockerfile: services/llm/Dockerfile
    image: lgrl-llm:latest
    command: ["lgrl-planner", "llm-serve", "--host", "0.0.0.0", "--port", "8081"]
    expose:
      - "8081"
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8081/v1/models', timeout=4).status == 200 else 1)"]
      interval: 10s
      timeout: 5s
      start_period: 30s
      retries: 5
    restart: unless-stopped

  # --- profile `replicas`: planner replicas on one Redis (answer cache) and one Postgres (traces) ---
  redis:
    profiles: ["replicas"]
    image: redis:7-alpine
    # The cache's own bound is LGRL_PLANNER_CACHE_MAX_ENTRIES; maxmemory is Redis's, evicting least
    # recently used keys if memory runs out first. No persistence needed: a lost answer is a miss.
    command: ["redis-server", "--maxmemory", "1gb", "--maxmemory-policy", "allkeys-lru", "--save", "", "--appendonly", "no"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  postgres:
    profiles: ["replicas"]
    image: postgres:16-alpine
    environment:
      POSTGRES_USER: lgrl
      POSTGRES_PASSWORD: ${LGRL_PG_PASSWORD:-lgrl-change-me}
      POSTGRES_DB: lgrl
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "lgrl", "-d", "lgrl"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  planner-a: &planner-replica
    profiles: ["replicas"]
    image: lgrl-planner:latest
    build:
      context: .
      dockerfile: services/planner/Dockerfile
    command: ["lgrl-planner", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
    env_file:
      - path: .env
        required: false
    environment:
      LGRL_PLANNER_BACKEND: ${LGRL_PLANNER_BACKEND:-rule}
      LGRL_PLANNER_CACHE_URL: redis://redis:6379/0
      LGRL_PLANNER_TRACE_URL: postgresql://lgrl:${LGRL_PG_PASSWORD:-lgrl-change-me}@postgres:5432/lgrl
    ports:
      - "${LGRL_REPLICA_A_PORT:-8001}:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4).status == 200 else 1)"]
      interval: 10s
      timeout: 5s
      start_period: 10s
      retries: 5
    depends_on:
      redis:
        condition: service_healthy
      postgres:
        condition: service_healthy
    restart: unless-stopped

  planner-b:
    <<: *planner-replica
    ports:
      - "${LGRL_REPLICA_B_PORT:-8002}:8000"

  trainer-replicas:
    profiles: ["replicas"]
    image: lgrl-trainer:latest
    build:
      context: .
      dockerfile: services/trainer/Dockerfile
    # As `trainer`, against both replicas: requests spread over them, and fail over when one is down.
    command:
      - sh
      - -c
      - >-
        exec lgrl-trainer train
        --env ${LGRL_TRAIN_ENV:-KeyCorridorS3R1}
        --method ${LGRL_TRAIN_METHOD:-lgrl}
        --frames ${LGRL_TRAIN_FRAMES:-1000000}
        --planner-url http://planner-a:8000,http://planner-b:8000
        --run-dir /runs/$${HOSTNAME}
        --resume
    env_file:
      - path: .env
        required: false
    volumes:
      - trainer-runs:/runs
    depends_on:
      planner-a:
        condition: service_healthy
      planner-b:
        condition: service_healthy
    restart: on-failure

volumes:
  planner-data:
  trainer-runs:
  postgres-data:
