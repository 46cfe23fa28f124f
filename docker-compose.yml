# The local stack: the service, Prometheus scraping it, Grafana with the DSPP dashboard.
#   docker compose up --build
# Service http://localhost:8000, Prometheus http://localhost:9090, Grafana http://localhost:3000
# (dashboard "DSPP humans", anonymous viewer; admin/admin to edit). Ports bind to loopback.
services:
  dspp:
    build: .
    image: dspp-humans:latest
    environment:
      DSPP_WORKERS: "2"
      # Nothing fronts the service here, so no forwarded header is believed; put a reverse
      # proxy's address here when one does.
      DSPP_TRUSTED_PROXIES: ""
    ports:
      - "127.0.0.1:8000:8000"

  prometheus:
    image: prom/prometheus:v2.53.4
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.retention.time=7d
    volumes:
      - ./deploy/prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      - dspp

  grafana:
    image: grafana/grafana:11.6.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/dspp.json
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      - prometheus
