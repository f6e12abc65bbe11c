# Two deployments from one file (README, "Deployments"):
#   docker compose up                      the embedded default: one registry, SQLite + a local volume
#   docker compose --profile scale up      a fleet: 2 registry replicas behind nginx on one port,
#                                          PostgreSQL, MinIO (S3-compatible blobs), an evaluation worker
x-registry: &registry
  build: .
  image: coral-registry:latest
  restart: unless-stopped
  environment: &registry-env
    CORAL_DATABASE_URL: postgresql+psycopg://coral:coral@postgres:5432/coral
    CORAL_STORAGE_URL: s3://coral-experts/blobs
    AWS_ENDPOINT_URL: http://minio:9000
    AWS_ACCESS_KEY_ID: coral
    AWS_SECRET_ACCESS_KEY: coral-secret
    AWS_DEFAULT_REGION: us-east-1
    CORAL_WORKERS: "2"
  depends_on:
    postgres: { condition: service_healthy }
    minio-init: { condition: service_completed_successfully }
  healthcheck:
    test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/healthz"]
    interval: 10s
    timeout: 3s
    retries: 5
  profiles: ["scale"]

services:
  registry:
    build: .
    image: coral-registry:latest
    restart: unless-stopped
    ports: ["8000:8000"]
    volumes: ["coral-data:/data"]
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/healthz"]
      interval: 10s
      timeout: 3s
      retries: 5

  postgres:
    image: postgres:16
    profiles: ["scale"]
    environment:
      POSTGRES_USER: coral
      POSTGRES_PASSWORD: coral
      POSTGRES_DB: coral
    volumes: ["pg-data:/var/lib/postgresql/data"]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U coral -d coral"]
      interval: 5s
      timeout: 3s
      retries: 10

  minio:
    image: minio/minio:latest
    profiles: ["scale"]
    command: server /data --console-address :9001
    environment:
      MINIO_ROOT_USER: coral
      MINIO_ROOT_PASSWORD: coral-secret
    volumes: ["minio-data:/data"]
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 3s
      retries: 10

  minio-init:
    image: minio/mc:latest
    profiles: ["scale"]
    depends_on:
      minio: { condition: service_healthy }
    entrypoint: ["/bin/sh", "-c", "mc alias set local http://minio:9000 coral coral-secret && mc mb --ignore-existing local/coral-experts"]

  # Replicas start together: migrations run once under a PostgreSQL advisory lock.
  registry-a:
    <<: *registry
  registry-b:
    <<: *registry

  lb:
    image: nginx:1.27
    profiles: ["scale"]
    ports: ["8080:8080"]
    volumes: ["./deploy/nginx.conf:/etc/nginx/nginx.conf:ro"]
    depends_on:
      registry-a: { condition: service_healthy }
      registry-b: { condition: service_healthy }
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8080/healthz"]
      interval: 10s
      timeout: 3s
      retries: 5

  eval-worker:
    image: coral-registry:latest
    profiles: ["scale"]
    restart: unless-stopped
    environment:
      CORAL_REGISTRY_URL: http://lb:8080
      CORAL_TOKEN: ${CORAL_EVAL_TOKEN:-}
      CORAL_CACHE_DIR: /cache
      CORAL_BASE_MODEL: /models/base.safetensors   # the frozen backbone checkpoint (coral-eval train-base output)
      CORAL_EVAL_INTERVAL: "600"
      # Set CORAL_EVAL_RAY_ADDRESS on the host (e.g. ray://ray-head:10001) to run the episodes on a Ray cluster.
      RAY_ADDRESS: ${CORAL_EVAL_RAY_ADDRESS:-}
    volumes: ["eval-cache:/cache", "./models:/models:ro"]
    depends_on:
      lb: { condition: service_healthy }
    command: ["sh", "-c", "while true; do coral-eval run --suite coral-tabletop --all --episodes 50 --workers 4 $${RAY_ADDRESS:+--ray $$RAY_ADDRESS} || true; sleep $${CORAL_EVAL_INTERVAL}; done"]

volumes:
  coral-data:
  pg-data:
  minio-data:
  eval-cache:
