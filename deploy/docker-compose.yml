# trajgen with Docker Compose (docs/deploy.md). Paths are relative to this file (deploy/).
#
#   docker compose -f deploy/docker-compose.yml up -d                              # CPU service
#   docker compose -f deploy/docker-compose.yml --profile gpu up -d trajgen-gpu    # GPU only
#   docker compose -f deploy/docker-compose.yml --profile observability up -d      # + Prometheus
#
# The CPU service publishes 8000/50051, the GPU one 8001/50052 (both overridable), so the two
# profiles never fight over a host port. The model directory is mounted read-only; by default it
# is the bundled model from this checkout (TRAJGEN_MODEL_DIR points elsewhere, e.g. a retrained one).

name: trajgen

x-trajgen: &trajgen
  environment: &trajgen-env
    TRAJGEN_MODEL: /models/default
    TRAJGEN_DRAIN_GRACE_S: "10"
    # No value: passed through from the shell when set there (bearer auth on), else unset (off).
    # (An empty value would be refused: the service rejects an empty token.)
    TRAJGEN_API_TOKEN:
  volumes:
    - type: bind
      source: ${TRAJGEN_MODEL_DIR:-../service/trajgen/models/default}
      target: /models/default
      read_only: true
  read_only: true           # root filesystem; /tmp is the one writable path
  tmpfs:
    - /tmp
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  # SIGTERM: readiness 503, queued work drains for TRAJGEN_DRAIN_GRACE_S, then exit 0; docker waits
  # stop_grace_period before SIGKILL (room for the drain and the gRPC server's own grace).
  stop_signal: SIGTERM
  stop_grace_period: 30s
  restart: unless-stopped
  healthcheck:
    test: ["CMD", "python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('TRAJGEN_HTTP__PORT', '8000'), timeout=4)"]
    interval: 10s
    timeout: 5s
    retries: 3
    start_period: 180s      # bind, load the model, compile every bucket (seconds on a CPU)
  logging:
    driver: json-file
    options: {max-size: "10m", max-file: "3"}

services:
  trajgen:
    <<: *trajgen
    image: trajgen:0.1.0
    build:
      context: ..
      dockerfile: Dockerfile
      args:
        JAX_EXTRA: ""
    ports:
      - "${TRAJGEN_HTTP_PORT:-8000}:8000"
      - "${TRAJGEN_GRPC_PORT:-50051}:50051"
    deploy:
      resources:
        limits:
          cpus: "4"
          memory: 4g
          pids: 512
        reservations:
          cpus: "1"
          memory: 1g

  trajgen-gpu:
    <<: *trajgen
    profiles: [gpu]
    image: trajgen:0.1.0-cuda12
    build:
      context: ..
      dockerfile: Dockerfile
      args:
        JAX_EXTRA: cuda12
    environment:
      <<: *trajgen-env
      # One process per GPU; jax preallocates 75 % of its memory by default, which is what we want
      # for a dedicated device. Lower it when the GPU is shared.
      XLA_PYTHON_CLIENT_MEM_FRACTION: "0.75"
    ports:
      - "${TRAJGEN_GPU_HTTP_PORT:-8001}:8000"
      - "${TRAJGEN_GPU_GRPC_PORT:-50052}:50051"
    deploy:
      resources:
        limits:
          cpus: "4"
          memory: 8g
          pids: 512
        reservations:
          cpus: "1"
          memory: 2g
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  prometheus:
    profiles: [observability]
    image: prom/prometheus:v3.5.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=7d
    volumes:
      - type: bind
        source: ./prometheus/prometheus.yml
        target: /etc/prometheus/prometheus.yml
        read_only: true
      - prometheus-data:/prometheus
    ports:
      - "${PROMETHEUS_PORT:-9090}:9090"
    restart: unless-stopped
    deploy:
      resources:
        limits:
          cpus: "1"
          memory: 1g

volumes:
  prometheus-data:
