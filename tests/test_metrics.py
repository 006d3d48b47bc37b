"""``/metrics``: the dashboard's Prometheus endpoint, scraped from the real app
over a real redis-server and parsed with ``prometheus_client``'s own parser.

- the ledger driven through its real scripts (claims, completions with stage timings,
  content, infrastructure and bad-input failures, a lost lease reaped, a release, an
  exclusion) and a worker registry with working, paused, quarantined and silent
  workers: every figure is the exact number the ledger holds; the attempt and timing
  scan is served from its cache within the scan interval and not repeated while the
  run's history does not move; a ledger that does not answer is ``farm_ledger_up 0``;
- the Grafana dashboard under ``deploy/monitoring/`` is valid JSON and every metric and
  label its queries name is in the endpoint's output; the scrape configuration scrapes
  the dashboard's path and default port;
- a real run (``farm worker`` processes rendering the generated sample with Blender,
  one unreadable sequence failing as bad input), scraped while it runs and after: the
  counts, frames, attempts and timings add up to the ledger's own numbers.
"""

from __future__ import annotations

import json
import math
import re
import time
import uuid
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from farm_testing import FAST, ROOT, stop_workers, tiny_run, wait_for
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families
from prometheus_client.samples import Sample

from farm.broker.celery_app import make_celery, publish_jobs
from farm.broker.connection import parse_redis_url
from farm.broker.embedded_redis import EmbeddedRedis
from farm.contract import FailureClass
from farm.dashboard.app import Dashboard, create_app
from farm.dashboard.routes.metrics import collector_of
from farm.local.run import start_local_worker
from farm.operator.metrics import STAGE_BUCKETS, STAGES
from farm.operator.views import overview
from farm.sample import SampleInfo, write_sample
from farm.scheduler.connection import connect
from farm.scheduler.ledger import JobState, Ledger
from farm.scheduler.submit import submit_run
from farm.storage.layout import read_manifest

pytestmark = [pytest.mark.redis]

MONITORING = ROOT / "deploy" / "monitoring"
TOKEN = "metrics-test-token-" + uuid.uuid4().hex


@dataclass
class Scrape:
    """One parsed answer of ``/metrics``."""

    text: str
    samples: list[Sample]
    types: dict[str, str]  # family name -> type

    def all(self, name: str, **labels: str) -> list[Sample]:
        return [
            s
            for s in self.samples
            if s.name == name and all(s.labels.get(k) == v for k, v in labels.items())
        ]

    def get(self, name: str, **labels: str) -> float:
        found = self.all(name, **labels)
        assert len(found) == 1, f"{name}{labels}: {len(found)} samples\n{self.text}"
        return found[0].value

    def total(self, name: str, **labels: str) -> float:
        return sum(s.value for s in self.all(name, **labels))

    def by(self, name: str, *keys: str, **labels: str) -> dict[tuple[str, ...], float]:
        return {tuple(s.labels[k] for k in keys): s.value for s in self.all(name, **labels)}


def scrape(client: TestClient) -> Scrape:
    res = client.get("/metrics")  # no token, no cookie: reading is open
    assert res.status_code == 200, res.text
    assert res.headers["content-type"].startswith("text/plain")
    families = list(text_string_to_metric_families(res.text))
    return Scrape(
        text=res.text,
        samples=[s for f in families for s in f.samples],
        types={f.name: f.type for f in families},
    )


@pytest.fixture
def served(redis_server: EmbeddedRedis) -> Iterator[tuple[Dashboard, TestClient]]:
    """The real dashboard app over the real server, as ``farm dashboard --redis`` builds it."""
    conn = connect(redis_server.url, settings=FAST)
    dash = Dashboard(conn=conn, token=TOKEN)
    with TestClient(create_app(dash), base_url="http://localhost") as client:
        yield dash, client
    conn.close()


# --- the ledger driven by hand -------------------------------------------------------------

RUN = "metrics"
T_SOLO = {"prepare_s": 0.3, "scene_s": 0.7, "settle_s": 1.5, "simulate_s": 3.0,
          "render_s": 12.0, "composite_s": 0.2, "labels_s": 0.3, "upload_s": 0.05,
          "total_s": 17.7}  # fmt: skip
T_PAIR = {"prepare_s": 0.2, "scene_s": 0.6, "settle_s": 4.0, "simulate_s": 40.0,
          "render_s": 700.0, "composite_s": 0.4, "labels_s": 0.5, "upload_s": 0.6,
          "total_s": 745.2}  # fmt: skip
T_LATE = {"prepare_s": 0.1, "scene_s": 0.5, "settle_s": 0.4, "simulate_s": 2.0,
          "render_s": 8.0, "composite_s": 0.1, "labels_s": 0.2, "upload_s": 0.02,
          "total_s": 11.1}  # fmt: skip


@dataclass
class Driven:
    solo: str
    pair0: str
    pair23: str
    pair1: str
    pair1_token: str
    led: Ledger


def _claim(led: Ledger, job: str, worker: str = "w1") -> str:
    token = uuid.uuid4().hex
    assert led.claim(job, worker, token).ok
    return token


def _complete(led: Ledger, job: str, token: str, timings: dict[str, float]) -> None:
    fields = {"timings": timings, "frames_done": 3, "stop_reason": "end"}
    ok = led.complete(job, token, fields).accepted
    assert ok


def drive(dash: Dashboard, sample: SampleInfo, out: Path) -> Driven:
    """Four jobs of the sample through the ledger's real scripts, and four workers."""
    led = dash.ledger
    submit_run(led, tiny_run(RUN, sample.dataset_root, sample.smpl_dir, out), lambda ids: None)
    ids = set(led.iter_jobs(RUN))
    solo = f"{RUN}/train/outdoors_solo_00_s0_f00000"
    pair0, pair23 = (f"{RUN}/test/courtyard_pair_00_s0_f{s:05d}" for s in (0, 23))
    pair1 = f"{RUN}/test/courtyard_pair_00_s1_f00000"
    assert ids == {solo, pair0, pair23, pair1}
    # Workers' claims with a short lease, so that one can run out for the reaper.
    short = Ledger(led.r, FAST.model_copy(update={"lease_s": 0.3, "heartbeat_s": 0.1}))

    _complete(short, solo, _claim(short, solo), T_SOLO)
    assert short.fail(pair0, _claim(short, pair0), FailureClass.SIMULATION, "exploded") is (
        JobState.QUEUED
    )
    _complete(short, pair0, _claim(short, pair0), T_PAIR)
    _claim(short, pair23, "w9")
    time.sleep(0.5)
    assert short.reap() == ([pair23], [])  # lost_worker, back to the queue
    token = _claim(short, pair23)
    assert short.fail(pair23, token, FailureClass.BAD_INPUT, "unreadable") is JobState.FAILED
    assert short.release(pair1, _claim(short, pair1), "worker stopped")
    token = _claim(short, pair1)
    assert short.heartbeat(pair1, token, frames_done=2, frames_expected=3)

    led.register_worker("w1", {"host": "h1", "device": "cpu"})
    led.set_worker_job("w1", pair1)
    led.register_worker("w2", {"host": "h2", "device": "cpu"})
    led.set_worker_fields("w2", state="paused", state_reason="disk full")
    led.register_worker("w3", {"host": "h3", "device": "gpu"})
    led.set_worker_fields("w3", state="quarantined", state_reason="device failed 3 times")
    led.register_worker("w4", {"host": "h4", "device": "cpu"})
    led.r.zadd(f"{led.p}:workers", {"w4": int((time.time() - 120) * 1000)})  # silent
    return Driven(solo, pair0, pair23, pair1, token, led)


def test_metrics_are_the_ledgers_numbers_cached_within_the_scan_interval(
    served: tuple[Dashboard, TestClient],
    sample_root: SampleInfo,
    tmp_path: Path,
    redis_server: EmbeddedRedis,
) -> None:
    dash, client = served
    d = drive(dash, sample_root, tmp_path / "out")
    collector, _ = collector_of(client.app)  # type: ignore[arg-type]
    assert collector.scan_interval_s == 15.0  # the default the docs name

    m = scrape(client)
    assert m.types["farm_jobs"] == "gauge" and m.types["farm_attempts"] == "counter"
    assert m.types["farm_stage_seconds"] == "histogram"
    assert m.get("farm_ledger_up") == 1
    assert m.get("farm_run_jobs", run=RUN) == 4
    assert m.by("farm_jobs", "state", run=RUN) == {
        ("planned",): 0, ("queued",): 0, ("running",): 1,
        ("succeeded",): 2, ("failed",): 1, ("excluded",): 0,
    }  # fmt: skip
    assert m.get("farm_run_done", run=RUN) == 0
    assert m.by("farm_failed_jobs", "failure_class", run=RUN) == {("bad_input",): 1}
    assert m.get("farm_frames_written", run=RUN) == 6
    assert m.get("farm_frames_rendering", run=RUN) == 2
    assert m.get("farm_frames_expected", run=RUN) == 9  # 3 + 3 done, 3 for the running one
    attempts = {
        ("succeeded", ""): 2,
        ("failed", "simulation"): 1,
        ("lost", "lost_worker"): 1,
        ("failed", "bad_input"): 1,
        ("released", ""): 1,
    }  # the running attempt is not finished: not counted yet
    assert m.by("farm_attempts_total", "outcome", "failure_class", run=RUN) == attempts
    assert sum(r.attempts for r in d.led.jobs(list(d.led.iter_jobs(RUN)))) == 6 + 1

    for stage in STAGES:
        key = f"{stage}_s"
        assert m.get("farm_stage_seconds_count", run=RUN, stage=stage) == 2
        assert math.isclose(
            m.get("farm_stage_seconds_sum", run=RUN, stage=stage), T_SOLO[key] + T_PAIR[key]
        )
        for le, n in m.by("farm_stage_seconds_bucket", "le", run=RUN, stage=stage).items():
            bound = float(le[0])
            assert n == sum(1 for t in (T_SOLO, T_PAIR) if t[key] <= bound), (stage, le)
        assert m.get("farm_stage_seconds_bucket", run=RUN, stage=stage, le="+Inf") == 2
    assert len(m.all("farm_stage_seconds_bucket", run=RUN, stage="render")) == (
        len(STAGE_BUCKETS) + 1
    )

    assert m.get("farm_workers_alive") == 3
    assert m.by("farm_workers", "state") == {
        ("working",): 1, ("idle",): 0, ("paused",): 1, ("quarantined",): 1, ("silent",): 1,
    }  # fmt: skip
    assert m.by("farm_worker_state", "worker", "host", "state") == {
        ("w1", "h1", "working"): 1,
        ("w2", "h2", "paused"): 1,
        ("w3", "h3", "quarantined"): 1,
        ("w4", "h4", "silent"): 1,
    }

    # Within the scan interval the attempts and timings are the last scan's; the
    # counts, frames and workers are read on every scrape.
    _complete(d.led, d.pair1, d.pair1_token, T_LATE)
    m = scrape(client)
    assert m.get("farm_jobs", run=RUN, state="succeeded") == 3
    assert m.get("farm_frames_written", run=RUN) == 9
    assert m.get("farm_attempts_total", run=RUN, outcome="succeeded", failure_class="") == 2
    assert m.get("farm_stage_seconds_count", run=RUN, stage="render") == 2
    age = m.get("farm_metrics_scan_age_seconds", run=RUN)
    assert 0 < age < collector.scan_interval_s
    assert m.get("farm_metrics_scan_seconds", run=RUN) >= 0

    collector.scan_interval_s = 0.0
    m = scrape(client)
    assert m.get("farm_attempts_total", run=RUN, outcome="succeeded", failure_class="") == 3
    assert m.get("farm_stage_seconds_count", run=RUN, stage="render") == 3
    assert m.get("farm_run_done", run=RUN) == 1
    fresh = m.get("farm_metrics_scan_age_seconds", run=RUN)
    assert fresh < age
    # Nothing happened in the run: no scan, however short the interval.
    time.sleep(0.2)
    m = scrape(client)
    assert m.get("farm_metrics_scan_age_seconds", run=RUN) >= fresh + 0.2

    # An excluded video leaves the stage histogram; its attempts stay counted.
    d.led.exclude(d.solo, "bad_video", who="test")
    m = scrape(client)
    assert m.get("farm_jobs", run=RUN, state="excluded") == 1
    assert m.get("farm_stage_seconds_count", run=RUN, stage="render") == 2
    assert math.isclose(
        m.get("farm_stage_seconds_sum", run=RUN, stage="render"),
        T_PAIR["render_s"] + T_LATE["render_s"],
    )
    assert m.get("farm_attempts_total", run=RUN, outcome="succeeded", failure_class="") == 3
    assert m.get("farm_frames_written", run=RUN) == 6

    # OpenMetrics on request, as Prometheus asks for it.
    res = client.get("/metrics", headers={"accept": "application/openmetrics-text"})
    assert res.status_code == 200 and "openmetrics" in res.headers["content-type"]
    assert res.text.rstrip().endswith("# EOF")

    # The ledger gone: the scrape still answers, and says so.
    redis_server.close()
    m = scrape(client)
    assert m.get("farm_ledger_up") == 0
    assert not m.all("farm_jobs")


def _panel_queries(board: dict) -> list[str]:
    exprs = []
    for panel in board["panels"]:
        targets = panel.get("targets", [])
        assert targets, f"panel {panel.get('title')!r} has no query"
        exprs += [t["expr"] for t in targets]
    for var in board.get("templating", {}).get("list", []):
        query = var.get("query")
        if isinstance(query, dict):
            exprs.append(query["query"])
        elif var.get("type") == "query":
            exprs.append(query)
    return exprs


_SELECTOR = re.compile(r"\b(farm_[a-z0-9_]+)\b(\{[^}]*\})?")
_BY = re.compile(r"\bby\s*\(([^)]*)\)")


def check_grafana_queries(m: Scrape) -> None:
    """Every metric a panel of the Grafana dashboard queries is in ``m`` (by sample
    name), with every label its selectors and ``by`` clauses name."""
    board = json.loads((MONITORING / "grafana-dashboard.json").read_text())
    labels_of: dict[str, set[str]] = {}
    for s in m.samples:
        labels_of.setdefault(s.name, set()).update(s.labels)
    exprs = _panel_queries(board)
    assert exprs
    for expr in exprs:
        names = _SELECTOR.findall(expr)
        assert names, f"query names no farm metric: {expr}"
        used: set[str] = set()
        for name, selector in names:
            assert name in labels_of, f"{name} (in {expr!r}) is not in /metrics' output"
            used |= labels_of[name]
            for label in re.findall(r"([a-zA-Z_][a-zA-Z0-9_]*)\s*(?:=~|!~|!=|=)", selector):
                assert label in labels_of[name], f"{name} has no label {label} ({expr!r})"
        for clause in _BY.findall(expr):
            for label in filter(None, (x.strip() for x in clause.split(","))):
                assert label in used, f"`by ({clause})` names {label}, unknown in {expr!r}"
        if "label_values(" in expr:
            name, label = re.search(r"label_values\((\w+),\s*(\w+)\)", expr).groups()
            assert label in labels_of[name], expr


def test_grafana_dashboard_queries_only_what_metrics_exposes_and_prometheus_scrapes_it(
    served: tuple[Dashboard, TestClient], sample_root: SampleInfo, tmp_path: Path
) -> None:
    dash, client = served
    drive(dash, sample_root, tmp_path / "out")
    m = scrape(client)
    check_grafana_queries(m)
    board = json.loads((MONITORING / "grafana-dashboard.json").read_text())
    ids = [p["id"] for p in board["panels"]]
    assert len(ids) == len(set(ids)) and board["uid"] and board["title"]

    config = yaml.safe_load((MONITORING / "prometheus.yml").read_text())
    (job,) = config["scrape_configs"]
    assert job["metrics_path"] == "/metrics"
    targets = [t for sc in job["static_configs"] for t in sc["targets"]]
    # The compose dashboard's published port (tests/test_deploy_faults.py checks it
    # against docker/compose.yaml); `farm dashboard`'s own 8321 is the commented job.
    assert targets == ["127.0.0.1:8080"], "the compose dashboard's published address and port"
    interval = float(job["scrape_interval"].removesuffix("s"))
    assert float(job["scrape_timeout"].removesuffix("s")) < interval
    readme = (MONITORING / "README.md").read_text()
    for name in sorted({s.name for s in m.samples}):
        family = re.sub(r"_(bucket|sum|count|total)$", "", name)
        assert family in readme, f"deploy/monitoring/README.md does not name {family}"


# --- a real run ----------------------------------------------------------------------------

LIVE = "live"
BROKEN = "broken_seq_00"


@pytest.fixture(scope="module")
def live_sample(tmp_path_factory: pytest.TempPathFactory) -> SampleInfo:
    """The generated sample plus one unreadable sequence (its job fails as bad input)."""
    sample = write_sample(tmp_path_factory.mktemp("metrics-sample"), n_frames=40,
                          width=180, height=320, seed=0)  # fmt: skip
    broken = sample.dataset_root / "sequenceFiles" / "validation" / f"{BROKEN}.pkl"
    broken.parent.mkdir(parents=True, exist_ok=True)
    broken.write_bytes(b"this is not a pickle")
    return sample


def _never_down(before: Scrape | None, now: Scrape) -> None:
    """Counters and the frames of succeeded videos never go down during a run without
    operators."""
    if before is None:
        return
    for name in ("farm_attempts_total", "farm_stage_seconds_count", "farm_frames_written"):
        old = {tuple(sorted(s.labels.items())): s.value for s in before.all(name)}
        new = {tuple(sorted(s.labels.items())): s.value for s in now.all(name)}
        for key, v in old.items():
            assert new.get(key, 0) >= v, (name, key, v, new.get(key))


def _consistent(m: Scrape) -> None:
    """What one scrape must agree with itself on."""
    assert m.get("farm_ledger_up") == 1
    assert m.total("farm_jobs", run=LIVE) == m.get("farm_run_jobs", run=LIVE)
    for stage in STAGES:
        buckets = sorted(
            (float(le), n)
            for (le,), n in m.by("farm_stage_seconds_bucket", "le", run=LIVE, stage=stage).items()
        )
        counts = [n for _, n in buckets]
        assert counts == sorted(counts), f"{stage} buckets are not cumulative"
        assert counts[-1] == m.get("farm_stage_seconds_count", run=LIVE, stage=stage)
    assert m.get("farm_workers_alive") == m.total("farm_workers") - m.total(
        "farm_workers", state="silent"
    )


@pytest.mark.blender
def test_metrics_scraped_during_a_real_run_add_up_to_the_ledger(
    served: tuple[Dashboard, TestClient],
    live_sample: SampleInfo,
    redis_server: EmbeddedRedis,
    tmp_path: Path,
) -> None:
    dash, client = served
    collector, _ = collector_of(client.app)  # type: ignore[arg-type]
    collector.scan_interval_s = 0.5
    led = dash.ledger
    celery = make_celery(parse_redis_url(redis_server.url), FAST)
    run = tiny_run(LIVE, live_sample.dataset_root, live_sample.smpl_dir, tmp_path / "out")
    submit_run(led, run, lambda ids: publish_jobs(celery, ids, FAST.queue))
    url = redis_server.url
    workers = [
        start_local_worker(url, f"mw{i}", FAST, tmp_path / "logs", work_dir=tmp_path / f"w{i}")
        for i in range(2)
    ]
    scrapes: list[Scrape] = []
    try:

        def finished() -> bool:
            m = scrape(client)
            _consistent(m)
            _never_down(scrapes[-1] if scrapes else None, m)
            # The ledger read right after has moved on from the scrape, never back.
            recs = led.jobs(list(led.iter_jobs(LIVE)))
            assert m.get("farm_run_jobs", run=LIVE) <= len(recs)
            assert m.total("farm_attempts_total", run=LIVE) <= sum(r.attempts for r in recs)
            done = sum(r.frames_done for r in recs if r.state is JobState.SUCCEEDED)
            assert m.get("farm_frames_written", run=LIVE) <= done
            scrapes.append(m)
            return bool(m.get("farm_run_done", run=LIVE))

        wait_for(finished, 900, "the run to finish", poll=0.5)
        during = [m for m in scrapes if m.get("farm_jobs", run=LIVE, state="running") > 0]
        assert during, "no scrape saw a running job"
        assert any(m.get("farm_workers_alive") == 2 for m in scrapes)

        collector.scan_interval_s = 0.0
        m = scrape(client)
        _consistent(m)
        check_grafana_queries(m)
        # Jobs by state: the ledger's counters and its per-state index sets.
        summary = led.summary(LIVE)
        assert m.by("farm_jobs", "state", run=LIVE) == {
            (s,): n for s, n in summary.by_state.items()
        }
        assert {s: n for (s,), n in m.by("farm_jobs", "state", run=LIVE).items()} == (
            led.counts(LIVE)
        )
        ids = list(led.iter_jobs(LIVE))
        recs = led.jobs(ids)
        assert m.get("farm_run_jobs", run=LIVE) == summary.total == len(ids) == 5
        succeeded = [r for r in recs if r.state is JobState.SUCCEEDED]
        failed = [r for r in recs if r.state is JobState.FAILED]
        assert len(succeeded) == 4 and [r.failure_class for r in failed] == ["bad_input"]
        assert m.by("farm_failed_jobs", "failure_class", run=LIVE) == {("bad_input",): 1}

        # Frames: the ledger's, the manifests' and the overview's.
        frames = sum(r.frames_done for r in succeeded)
        assert frames == 4 * 3
        assert m.get("farm_frames_written", run=LIVE) == frames
        assert frames == sum(len(read_manifest(Path(r.output)).frames) for r in succeeded)
        assert m.get("farm_frames_rendering", run=LIVE) == 0
        ov = overview(dash.tracker(LIVE))
        assert m.get("farm_frames_expected", run=LIVE) == ov.frames_expected == frames
        assert ov.frames_done == frames

        # Attempts: every job's attempt records, and the failure counters on its hash.
        records = Counter(
            (a.outcome, a.failure_class or "")
            for i in ids
            for a in led.attempts(i)
            if a.ended_at is not None
        )
        assert m.by("farm_attempts_total", "outcome", "failure_class", run=LIVE) == dict(records)
        assert m.total("farm_attempts_total", run=LIVE) == sum(r.attempts for r in recs)
        failures = m.total("farm_attempts_total", run=LIVE, outcome="failed") + m.total(
            "farm_attempts_total", run=LIVE, outcome="lost"
        )
        at_once = m.get(
            "farm_attempts_total", run=LIVE, outcome="failed", failure_class="bad_input"
        )
        assert at_once == 1  # bad input fails the job at once, counted by no cap
        assert failures - at_once == sum(r.content_failures + r.infra_failures for r in recs)
        assert m.total("farm_attempts_total", run=LIVE, outcome="succeeded") >= len(succeeded)

        # Stage timings: the succeeded jobs' own.
        for stage in STAGES:
            values = [float(r.timings[f"{stage}_s"]) for r in succeeded]
            assert m.get("farm_stage_seconds_count", run=LIVE, stage=stage) == len(succeeded)
            assert math.isclose(
                m.get("farm_stage_seconds_sum", run=LIVE, stage=stage),
                math.fsum(values),
                rel_tol=1e-9,
                abs_tol=1e-9,
            )
        assert m.get("farm_stage_seconds_sum", run=LIVE, stage="render") > 0
        assert m.get("farm_workers_alive") == 2
    finally:
        stop_workers(*workers)
    # Stopped workers leave the registry.
    m = scrape(client)
    assert m.get("farm_workers_alive") == 0 and m.total("farm_workers") == 0
