# Redis, the API and the stage workers (ingest+sfm, nerf, humans) sharing one store volume (local-folder backend).
# Episodes to process by server path go under ./data/episodes/<tenant> (mounted read-only at /data/episodes).
x-env: &env
  SITCOMS3D_REDIS_URL: redis://redis:6379/0
  SITCOMS3D_STORE_BACKEND: local
  SITCOMS3D_STORE_ROOT: /data/store
  SITCOMS3D_ALLOWED_ROOTS: '["/data/episodes"]'
  SITCOMS3D_API_KEYS: ${SITCOMS3D_API_KEYS:-dev-key:dev}

services:
  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
    volumes: [redis-data:/data]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s

  api:
    build: {context: ., dockerfile: deploy/Dockerfile}
    command: ["sitcoms3d", "serve", "--host", "0.0.0.0", "--port", "8000"]
    environment: *env
    ports: ["8000:8000"]
    volumes: [store:/data/store, ./data/episodes:/data/episodes:ro]
    depends_on: {redis: {condition: service_healthy}}

  worker-sfm:  # ingest (reads the episode's media) and sfm; a comma list of queues is one worker
    build: {context: ., dockerfile: deploy/Dockerfile}
    command: ["sitcoms3d", "worker", "--queue", "ingest,sfm", "--concurrency", "1"]
    environment: *env
    volumes: [store:/data/store, ./data/episodes:/data/episodes:ro]
    depends_on: {redis: {condition: service_healthy}}

  worker-nerf:
    build: {context: ., dockerfile: deploy/Dockerfile}
    command: ["sitcoms3d", "worker", "--queue", "nerf", "--concurrency", "1"]
    environment: *env
    volumes: [store:/data/store, ./data/episodes:/data/episodes:ro]
    depends_on: {redis: {condition: service_healthy}}

  worker-humans:
    build: {context: ., dockerfile: deploy/Dockerfile}
    command: ["sitcoms3d", "worker", "--queue", "humans", "--concurrency", "1"]
    environment: *env
    volumes: [store:/data/store, ./data/episodes:/data/episodes:ro]
    depends_on: {redis: {condition: service_healthy}}

  worker-analytics:
    build: {context: ., dockerfile: deploy/Dockerfile}
    command: ["sitcoms3d", "worker", "--queue", "analytics", "--concurrency", "1"]
    environment: *env
    volumes: [store:/data/store]
    depends_on: {redis: {condition: service_healthy}}

volumes:
  store:
  redis-data:
