# Alerting rules for the blanketgen-farm metrics (deploy/monitoring/README.md lists
# them; farm/operator/metrics.py serves them at the dashboard's /metrics). Loaded by
# prometheus.yml (rule_files); tests/test_alert_rules.py runs `promtool check rules` on
# this file and checks that every metric used here is one the collector exposes.
#
# The stall check is the farm's own (farm/operator/alerts.py): `farm status` and the
# dashboard's overview show the same alerts, with the workers named.
groups:
  - name: blanketgen-farm
    rules:
      - alert: FarmRunStalled
        expr: max by (run, stage) (farm_run_stalled) == 1
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "run {{ $labels.run }}: {{ $labels.stage }} jobs are stalled"
          description: >-
            Queued {{ $labels.stage }} jobs of run {{ $labels.run }} cannot go on: no
            alive worker can take them, or nothing was claimed for several leases
            (stage "any"). `farm status --run {{ $labels.run }}` names the workers.

      - alert: FarmNoWorkers
        expr: max by (run) (farm_alerts{kind="no_workers"}) > 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "run {{ $labels.run }}: queued jobs and no live worker takes them"
          description: >-
            Start a worker of the stage (`farm worker --stages ...`), or see which ones
            went silent in `farm status --run {{ $labels.run }}`.

      - alert: FarmWorkerQuarantined
        expr: max(farm_workers{state="quarantined"}) > 0
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value }} worker(s) quarantined: their render device failed job after job"
          description: >-
            A quarantined worker claims nothing until it is restarted; check its GPU
            (the dashboard's workers page has the reason).

      - alert: FarmWorkerDiskPaused
        expr: max(farm_workers{state="paused"}) > 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value }} worker(s) paused on a full or read-only disk"
          description: >-
            A paused worker claims nothing until its scratch disk or output root has
            room again (FARM_MIN_FREE_MB).

      - alert: FarmHighFailureRate
        expr: >-
          sum by (run) (increase(farm_attempts_total{outcome=~"failed|lost"}[30m]))
          / sum by (run) (increase(farm_attempts_total[30m])) > 0.25
          and sum by (run) (increase(farm_attempts_total[30m])) >= 8
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "run {{ $labels.run }}: over a quarter of the attempts of the last 30 min failed"
          description: >-
            `farm status --run {{ $labels.run }}` lists the recent failures by class.

      - alert: FarmLedgerDown
        expr: max(farm_ledger_up) == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "the farm's ledger (Redis) does not answer the dashboard"
          description: >-
            Workers cannot claim or record jobs while it is down; the dashboard's pages
            say since when they are stale.
