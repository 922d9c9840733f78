# Prometheus for the compose observability profile (deploy/docker-compose.yml).
# /metrics needs no token, so scraping works with TRAJGEN_API_TOKEN set too.
global:
  scrape_interval: 5s
  evaluation_interval: 15s

scrape_configs:
  - job_name: trajgen
    metrics_path: /metrics
    scheme: http
    static_configs:
      # Container port 8000 on the compose network (not the published host port). A service
      # that is not running (trajgen-gpu without the gpu profile) simply shows as down.
      - targets: ["trajgen:8000"]
        labels: {accelerator: cpu}
      - targets: ["trajgen-gpu:8000"]
        labels: {accelerator: gpu}
