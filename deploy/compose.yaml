# mltfarm on one host: redis (AOF, password), api, scheduler, merger and N workers sharing
# one result volume.  Copy .env.example to .env, set the secrets, then:
#   docker compose -f deploy/compose.yaml --env-file deploy/.env up -d --scale worker=4
#
# Restart policies: every service is `unless-stopped`: docker restarts it after any exit
# it did not ask for (a crash, the OOM killer, exit 0 of a worker whose slots all died), and
# leaves it down after `docker compose stop`. None of them loses work by restarting:
#   redis      AOF (fsync every second) brings the queue and job state back;
#   api        stateless;
#   scheduler  reconciles every active job from Redis, idempotently;
#   merger     resumes from its checkpoint; a standby takes the lock when the TTL lapses;
#   worker     its leases expire and its tasks go to other workers (fenced: a late result
#              of the dead one is rejected).
# Docker's backoff doubles up to a minute; `docker ps` shows the restart count, and
# /v1/components the scheduler's and merger's heartbeats (`lost` when they stop).
x-farm: &farm
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  image: mltfarm:latest
  restart: unless-stopped  # see above
  environment: &farm-env
    MLTFARM_REDIS_URL: redis://:${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}@redis:6379/0
    MLTFARM_STORAGE_DIR: /data
    MLTFARM_LEASE_SECONDS: ${MLTFARM_LEASE_SECONDS:-30}
    MLTFARM_LOG_LEVEL: ${MLTFARM_LOG_LEVEL:-INFO}
  volumes:
    - results:/data
  depends_on:
    redis:
      condition: service_healthy

services:
  redis:
    image: redis:7.2-alpine
    restart: unless-stopped  # see above: AOF restores the state store
    command:
      - redis-server
      - --appendonly
      - "yes"
      - --appendfsync
      - everysec
      - --requirepass
      - ${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD-SHELL", "redis-cli -a \"$$REDIS_PASSWORD\" --no-auth-warning ping | grep -q PONG"]
      interval: 5s
      timeout: 3s
      retries: 20
    environment:
      REDIS_PASSWORD: ${REDIS_PASSWORD}

  api:
    <<: *farm
    command: ["api", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      <<: *farm-env
      MLTFARM_API_TOKEN: ${MLTFARM_API_TOKEN:?set MLTFARM_API_TOKEN in .env}
    ports:
      - "${MLTFARM_API_PORT:-8000}:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"]
      interval: 10s
      timeout: 5s
      retries: 5

  scheduler:
    <<: *farm
    command: ["scheduler"]

  merger:
    <<: *farm
    command: ["merger"]
    stop_grace_period: 30s

  worker:
    <<: *farm
    command: ["worker"]
    environment:
      <<: *farm-env
      MLTFARM_SHUTDOWN_GRACE_SECONDS: ${MLTFARM_SHUTDOWN_GRACE_SECONDS:-20}
    stop_grace_period: 30s
    deploy:
      replicas: ${MLTFARM_WORKERS:-2}

volumes:
  results:
  redis-data:
