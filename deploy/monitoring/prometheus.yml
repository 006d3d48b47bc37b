# Prometheus scrape configuration for the blanketgen-farm dashboard's /metrics
# (farm/operator/metrics.py lists every metric). Use it as is
# (prometheus --config.file=deploy/monitoring/prometheus.yml) or copy the job into your
# own configuration's scrape_configs.
#
# The dashboard binds to 127.0.0.1 by default, so run Prometheus on the same machine,
# or start the dashboard where Prometheus can reach it (`farm dashboard --host ADDR`:
# anyone who reaches that port can read the run; actions still need the token).
# /metrics needs no token. Each scrape reads the ledger (one small read per run, plus
# an incremental scan of attempts and timings at most every 15 s), so an interval of
# 15-60 s is plenty; a first scrape of a 100,000-job run reads every job once and can
# take seconds, hence the generous timeout.
global:
  scrape_interval: 30s
  evaluation_interval: 30s

# The farm's alerting rules, next to this file (route them with your Alertmanager).
rule_files:
  - alerts.yml

scrape_configs:
  - job_name: blanketgen-farm
    metrics_path: /metrics
    scrape_interval: 30s
    scrape_timeout: 25s
    static_configs:
      # The compose dashboard (docker/compose.yaml): container port 8080, published on
      # FARM_DASHBOARD_BIND:FARM_DASHBOARD_HOST_PORT, 127.0.0.1:8080 by default.
      - targets: ["127.0.0.1:8080"]
        labels:
          farm: blanketgen
  # A `farm dashboard` started by hand listens on 127.0.0.1:8321 unless --host/--port
  # say otherwise (the local mode, Slurm):
  # - job_name: blanketgen-farm-local
  #   metrics_path: /metrics
  #   scrape_timeout: 25s
  #   static_configs:
  #     - targets: ["127.0.0.1:8321"]
  #       labels:
  #         farm: blanketgen

  # On Kubernetes (deploy/k8s/dashboard.yaml): the farm-dashboard Service on port 8080.
  # deploy/k8s/networkpolicy.yaml admits only the farm's own pods to it: add the
  # namespace of your Prometheus to the farm-dashboard-ingress rule first, e.g.
  #   - namespaceSelector:
  #       matchLabels:
  #         kubernetes.io/metadata.name: monitoring
  # - job_name: blanketgen-farm-k8s
  #   metrics_path: /metrics
  #   scrape_timeout: 25s
  #   static_configs:
  #     - targets: ["farm-dashboard.blanketgen-farm.svc:8080"]
  #       labels:
  #         farm: blanketgen
