# Triton (GPU), the gateway, Prometheus and Grafana.  docker compose -f docker/compose.yaml up --build
# gateway :8080, Triton :8000 (HTTP) :8001 (gRPC) :8002 (metrics), Prometheus :9090, Grafana :3000
# Triton serves Epona (the GPU configuration's warm-up has its shapes) from the checkpoint you converted
# (docs/epona.md: Running Epona): `disk convert-epona ... --out ckpt/epona-nuplan` at the repository root, or
# EPONA_CHECKPOINT=/path/to/folder docker compose -f docker/compose.yaml up --build
services:
  triton:
    build: {context: .., dockerfile: docker/triton.Dockerfile}
    image: disk-triton
    shm_size: 1gb
    environment:
      DISK_MODEL: epona
      DISK_CHECKPOINT: /checkpoints/epona
    volumes:
      # the long syntax creates no missing host folder: without the checkpoint, `up` fails at once
      # (the files must be readable by the image's uid 10001)
      - type: bind
        source: ${EPONA_CHECKPOINT:-../ckpt/epona-nuplan}
        target: /checkpoints/epona
        read_only: true
    ports: ["8000:8000", "8001:8001", "8002:8002"]
    deploy:
      resources:
        reservations:
          devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]
    healthcheck:
      test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/v2/health/ready')"]
      interval: 10s
      timeout: 3s
      retries: 30
      start_period: 600s  # Epona's four model processes load their weights from the checkpoint
  gateway:
    build: {context: .., dockerfile: docker/gateway.Dockerfile}
    image: disk-gateway
    environment:
      DISK_TRITON_URLS: "triton:8001"
      # the model Triton runs: the gateway checks client frames against its frame size (Epona's
      # configuration, the shapes configs/gpu.pbtxt warms up)
      DISK_MODEL: epona
      DISK_MAX_CONCURRENCY: "16"
    ports: ["8080:8080"]
    depends_on:
      triton: {condition: service_healthy}
  prometheus:
    image: prom/prometheus:v2.53.0
    volumes:
      - "./prometheus.yml:/etc/prometheus/prometheus.yml:ro"
      - "./prometheus-rules.yml:/etc/prometheus/prometheus-rules.yml:ro"
    ports: ["9090:9090"]
  grafana:
    image: grafana/grafana:11.1.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: "Viewer"
    volumes:
      - "./grafana/provisioning:/etc/grafana/provisioning:ro"
      - "./grafana/dashboards:/var/lib/grafana/dashboards:ro"
    ports: ["3000:3000"]
    depends_on: [prometheus]
