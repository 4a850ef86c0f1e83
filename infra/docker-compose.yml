# Prefect server on PostgreSQL, a Ray head and a Ray worker, and `medpnet serve` running the deployments.
# export RAY_AUTH_TOKEN=$(openssl rand -hex 32)   # the Ray cluster's token (Ray 2.61 requires one), once
# docker compose -f infra/docker-compose.yml up --build ; the UI is then at http://localhost:4200
# Scale workers: docker compose -f infra/docker-compose.yml up --scale ray-worker=4
name: medpnet

x-medpnet: &medpnet
  image: medpnet-worker:0.1.0
  build:
    context: ..
    dockerfile: infra/Dockerfile.worker
  volumes:
    - medpnet-data:/data  # inbox, archive, catalog, models: the same path on every node
  environment: &env
    PREFECT_API_URL: http://prefect-server:4200/api
    PREFECT_SERVER_ANALYTICS_ENABLED: "false"
    MEDPNET_WORKDIR: /data
    # Ray 2.61 runs a cluster with token authentication: every node and driver holds the same token.
    RAY_AUTH_MODE: token
    RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?export RAY_AUTH_TOKEN first (the output of openssl rand -hex 32)}

services:
  postgres:
    image: postgres:16.6
    environment:
      POSTGRES_USER: prefect
      POSTGRES_PASSWORD: prefect
      POSTGRES_DB: prefect
    volumes:
      - prefect-db:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U prefect -d prefect"]
      interval: 5s
      timeout: 5s
      retries: 10

  prefect-server:
    <<: *medpnet
    command: ["prefect", "server", "start", "--host", "0.0.0.0", "--port", "4200"]
    environment:
      PREFECT_API_DATABASE_CONNECTION_URL: postgresql+asyncpg://prefect:prefect@postgres:5432/prefect
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
      PREFECT_UI_API_URL: http://localhost:4200/api
    ports:
      - "4200:4200"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:4200/api/health')"]
      interval: 5s
      timeout: 5s
      retries: 20

  ray-head:
    <<: *medpnet
    # num-cpus=0: the head schedules, the workers compute (so adding workers is the only scaling knob).
    command: ["ray", "start", "--head", "--port", "6379", "--num-cpus", "0", "--dashboard-host", "0.0.0.0",
              "--ray-client-server-port", "10001", "--block"]
    ports:
      - "8265:8265"  # Ray dashboard
      - "10001:10001"  # Ray client (ray://localhost:10001 from a laptop)
    shm_size: 2gb

  ray-worker:
    <<: *medpnet
    command: ["ray", "start", "--address", "ray-head:6379", "--block"]
    depends_on: [ray-head]
    shm_size: 2gb

  medpnet-serve:
    <<: *medpnet
    # Serves nightly, backfill, retrain-fusion and retrain-coarse; the flows join the Ray cluster as drivers.
    command: ["medpnet", "serve", "--ray-address", "ray-head:6379"]
    environment:
      <<: *env
      RAY_ADDRESS: ray-head:6379
    depends_on:
      prefect-server:
        condition: service_healthy
      ray-head:
        condition: service_started

volumes:
  prefect-db:
  medpnet-data:
