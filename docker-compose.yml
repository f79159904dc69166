# A tolfarm render farm: Redis (durable: AOF fsynced every second; never evicts a job's keys),
# the REST API, and workers that scale with `docker compose up --scale worker=N`.
#
#   TOLFARM_API_TOKENS=alice:<a token of 16+ characters> docker compose up --scale worker=4
#   curl -s -H "Authorization: Bearer <the token>" localhost:8000/readyz
#
# The API listens on all interfaces here, so it needs API tokens (README, "Security"): compose
# refuses to start without TOLFARM_API_TOKENS. Set REDIS_PASSWORD in the environment (or an .env
# file) to require a Redis password; every service reads it through REDIS_URL. For TLS use a
# rediss:// URL (see service/settings.py).
# The API and the workers run in the stock Python image a copy of this repository that the
# `install` service pip-installs into the shared `venv` volume on the first start; after
# updating the repository, `docker compose down -v` (which also drops Redis's data) or
# `docker volume rm <project>_venv` makes the next start install it again.
x-tolfarm: &tolfarm
  image: python:3.11-slim
  working_dir: /app
  volumes:
    - .:/app:ro
    - venv:/venv
  environment:
    REDIS_URL: "redis://:${REDIS_PASSWORD:-change-me}@redis:6379/0"
    TOLFARM_API_TOKENS: "${TOLFARM_API_TOKENS:?set TOLFARM_API_TOKENS (README, Security): the API listens on all interfaces}"
    PATH: /venv/bin:/usr/local/bin:/usr/bin:/bin
    NUMBA_CACHE_DIR: /tmp/numba
  depends_on:
    redis:
      condition: service_healthy
    install:
      condition: service_completed_successfully
  restart: unless-stopped

services:
  install:
    image: python:3.11-slim
    volumes:
      - .:/src:ro
      - venv:/venv
    command: ["sh", "-c", "test -x /venv/bin/tolfarm || (python -m venv /venv && cp -r /src /tmp/tolfarm && /venv/bin/pip install -q /tmp/tolfarm)"]

  redis:
    image: redis:7.0
    command:
      - redis-server
      - --appendonly
      - "yes"
      - --appendfsync
      - everysec
      # Tasks, results and job state must never be evicted: refuse writes instead (the API
      # answers 507 near the limit rather than losing a job half-way).
      - --maxmemory
      - ${REDIS_MAXMEMORY:-2gb}
      - --maxmemory-policy
      - noeviction
      - --requirepass
      - ${REDIS_PASSWORD:-change-me}
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD-SHELL", "redis-cli -a \"$${REDIS_PASSWORD:-change-me}\" --no-auth-warning ping | grep PONG"]
      interval: 2s
      timeout: 2s
      retries: 30
    environment:
      REDIS_PASSWORD: ${REDIS_PASSWORD:-change-me}
    restart: unless-stopped

  api:
    <<: *tolfarm
    command: ["tolfarm", "serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "8000:8000"
    healthcheck:
      # /healthz: the one endpoint without a token (/readyz, which also pings Redis, needs one)
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"]
      interval: 5s
      timeout: 3s
      retries: 10

  worker:
    <<: *tolfarm
    # One worker process per container (scale containers with --scale worker=N); give each a
    # core. SIGTERM (docker stop) hands the current task back at once.
    command: ["tolfarm", "worker", "--concurrency", "1"]
    stop_grace_period: 30s

volumes:
  redis-data:
  venv:
