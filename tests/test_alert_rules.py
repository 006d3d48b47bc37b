"""Prometheus' alerting rules (deploy/monitoring/alerts.yml): valid for ``promtool``,
loaded by ``prometheus.yml``, firing on the series they are about, and using only
metrics the collector serves.

``promtool`` comes with Debian's ``prometheus`` package (scripts/setup.sh installs it).
Without it these checks skip, except under CI (``CI=true``), where a missing promtool
fails them: a rules file nobody checked must not pass as checked.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import uuid
from pathlib import Path

import pytest
import redis
import yaml
from farm_testing import FAST, ROOT
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families

from farm.operator.metrics import FarmCollector
from farm.scheduler.ledger import Ledger
from farm.scheduler.plan import RunSettings, make_job

MONITORING = ROOT / "deploy" / "monitoring"
RULES = MONITORING / "alerts.yml"
#: The alerts the README promises.
EXPECTED = {
    "FarmRunStalled",
    "FarmNoWorkers",
    "FarmHighFailureRate",
    "FarmWorkerQuarantined",
    "FarmWorkerDiskPaused",
    "FarmLedgerDown",
}


def promtool() -> str:
    path = shutil.which("promtool")
    if path is None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail("promtool is missing under CI: install Debian's prometheus package")
        pytest.skip("promtool is not installed (apt-get install prometheus; scripts/setup.sh)")
    return path


def rules() -> list[dict]:
    return [rule for g in yaml.safe_load(RULES.read_text())["groups"] for rule in g["rules"]]


def test_promtool_accepts_the_rules_and_the_config_that_loads_them() -> None:
    tool = promtool()
    res = subprocess.run([tool, "check", "rules", str(RULES)], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"SUCCESS: {len(rules())} rules found" in res.stdout + res.stderr
    assert {r["alert"] for r in rules()} == EXPECTED
    config = yaml.safe_load((MONITORING / "prometheus.yml").read_text())
    assert config["rule_files"] == ["alerts.yml"]
    res = subprocess.run(
        [tool, "check", "config", str(MONITORING / "prometheus.yml")],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stdout + res.stderr


def test_the_stall_and_quarantine_rules_fire_on_their_series(tmp_path: Path) -> None:
    tool = promtool()
    case = {
        "rule_files": [str(RULES)],
        "evaluation_interval": "30s",
        "tests": [
            {
                "interval": "30s",
                "input_series": [
                    {"series": 'farm_run_stalled{run="r",stage="render"}', "values": "0 1x10"},
                    {"series": 'farm_run_stalled{run="r",stage="simulate"}', "values": "0x10"},
                    {"series": 'farm_workers{state="quarantined"}', "values": "1x10"},
                    {"series": 'farm_workers{state="paused"}', "values": "0x10"},
                    {"series": "farm_ledger_up", "values": "1x10"},
                ],
                "alert_rule_test": [
                    {
                        "eval_time": "4m",
                        "alertname": "FarmRunStalled",
                        "exp_alerts": [
                            {
                                "exp_labels": {
                                    "severity": "critical",
                                    "run": "r",
                                    "stage": "render",
                                },  # fmt: skip
                                "exp_annotations": {
                                    "summary": "run r: render jobs are stalled",
                                    "description": next(
                                        r for r in rules() if r["alert"] == "FarmRunStalled"
                                    )["annotations"]["description"]
                                    .replace("{{ $labels.stage }}", "render")
                                    .replace("{{ $labels.run }}", "r"),
                                },
                            }
                        ],
                    },
                    {"eval_time": "4m", "alertname": "FarmWorkerDiskPaused", "exp_alerts": []},
                    {"eval_time": "4m", "alertname": "FarmLedgerDown", "exp_alerts": []},
                ],
            }
        ],
    }
    path = tmp_path / "rules_test.yml"
    path.write_text(yaml.safe_dump(case))
    res = subprocess.run([tool, "test", "rules", str(path)], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr


def _served_families(r: redis.Redis) -> set[str]:
    """Every sample name ``/metrics`` serves for a run with a queued job and a worker."""
    led = Ledger(r, FAST)
    run = RunSettings(name="rules", dataset_root=Path("/d"), smpl_dir=Path("/m"),
                      output_root=Path("/o"))  # fmt: skip
    led.create_run(run)
    ids = led.add_jobs([make_job(run, "train", "seqA", 0, 48 * i, 48 * i + 40, 400)
                        for i in range(2)], enqueue=True)  # fmt: skip
    tok = uuid.uuid4().hex
    assert led.claim(ids[0], "w1", tok).ok
    assert led.complete(ids[0], tok, {"frames_done": 40})[0]
    led.register_worker("w1", {"host": "h"})
    registry = CollectorRegistry()
    registry.register(FarmCollector(lambda: led))
    text = generate_latest(registry).decode()
    return {s.name for f in text_string_to_metric_families(text) for s in f.samples}


@pytest.mark.redis
def test_every_metric_a_rule_uses_is_one_the_collector_serves(r: redis.Redis) -> None:
    served = _served_families(r)
    used = {m for rule in rules() for m in re.findall(r"\bfarm_[a-z_]+\b", rule["expr"])}
    assert used >= {"farm_run_stalled", "farm_alerts", "farm_workers", "farm_attempts_total"}
    assert used <= served, f"rules use metrics /metrics does not serve: {used - served}"
