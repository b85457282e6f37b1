# The whole service on one host: `docker compose up -d`, more workers: `docker compose up -d --scale worker=3`.
# First admin key: `docker compose run --rm migrate beamtune keys create admin --role admin`.
x-beamtune: &beamtune
  build: .
  image: beamtune:latest
  environment: &env
    BEAMTUNE_DATABASE_URL: postgresql+psycopg://beamtune:beamtune@postgres:5432/beamtune
    BEAMTUNE_REDIS_URL: redis://redis:6379/0
    BEAMTUNE_MACHINES: /etc/beamtune/machines.toml
    BEAMTUNE_LOG_JSON: "1"
  volumes:
    - ./deploy/machines.toml:/etc/beamtune/machines.toml:ro
  restart: unless-stopped

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: beamtune
      POSTGRES_PASSWORD: beamtune
      POSTGRES_DB: beamtune
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U beamtune -d beamtune"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redisdata:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  migrate:
    <<: *beamtune
    command: ["beamtune", "db", "upgrade"]
    restart: "no"
    depends_on:
      postgres:
        condition: service_healthy

  api:
    <<: *beamtune
    command: ["beamtune", "--log-json", "serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "8000:8000"
    depends_on:
      migrate:
        condition: service_completed_successfully
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/health').status != 200)"]
      interval: 15s
      timeout: 5s
      retries: 5

  worker:
    <<: *beamtune
    command: ["beamtune", "--log-json", "worker", "--queues", "machine,offline"]
    depends_on:
      migrate:
        condition: service_completed_successfully
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import os,redis,sys; from rq import Worker; r=redis.Redis.from_url(os.environ['BEAMTUNE_REDIS_URL']); sys.exit(0 if any(w.pid == 1 or w.hostname == os.uname().nodename for w in Worker.all(connection=r)) else 1)"]
      interval: 30s
      timeout: 10s
      retries: 3

  scheduler:
    <<: *beamtune
    command: ["beamtune", "--log-json", "scheduler", "--interval", "5"]
    depends_on:
      migrate:
        condition: service_completed_successfully
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "beamtune", "db", "current"]
      interval: 60s
      timeout: 20s
      retries: 3

volumes:
  pgdata:
  redisdata:
