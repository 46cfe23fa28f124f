# Prometheus for the local stack (docker-compose.yml): scrapes the service by its compose name.
# tests/test_deploy.py runs a real Prometheus on this file with the target pointed at a test server.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: dspp
    metrics_path: /metrics
    static_configs:
      - targets: ["dspp:8000"]
