"""The stall check (:mod:`farm.operator.alerts`): over constructed worker rows, then
through the ledger's real scripts into ``farm status --json``, its table, ``/metrics``
and the overview fragment; and a finished run's throughput, which must stay put."""

from __future__ import annotations

import json
import time
import uuid
from pathlib import Path

import pytest
import redis
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families
from typer.testing import CliRunner

from farm.broker.embedded_redis import EmbeddedRedis
from farm.cli import app
from farm.dashboard.app import Dashboard, create_app
from farm.operator.alerts import STALL_AFTER_LEASES, stall_alerts
from farm.operator.tracker import RunTracker
from farm.operator.views import WorkerRow, overview, overview_by_scan
from farm.scheduler.connection import connect
from farm.scheduler.ledger import Ledger
from farm.scheduler.plan import RunSettings, make_job
from farm.settings import FarmSettings

NOW = 1_800_000_000.0
LEASE = 10.0


def row(name: str, state: str = "idle", *, alive: bool = True, stages: str = "all",
        reason: str = "", since: float | None = None, age: float = 1.0) -> WorkerRow:  # fmt: skip
    fields = {"stages": stages}
    if since is not None:
        fields["state_since"] = str(int(since * 1000))
    return WorkerRow(
        name=name,
        heartbeat_age_s=age,
        alive=alive,
        state=state if alive else "silent",
        state_reason=reason,
        fields=fields,
    )


def check(queued: dict[str, int], workers: list[WorkerRow], **kw: object) -> list:
    return stall_alerts(queued, workers, now=NOW, lease_s=LEASE, **kw)  # type: ignore[arg-type]


# --- the check over worker rows ---------------------------------------------------------------


def test_the_only_worker_quarantined_stalls_the_queue() -> None:
    sick = row("gpu-1", "quarantined", reason="3 device failures in a row", since=NOW - 30)
    (a,) = check({"all": 4}, [sick])
    assert (a.kind, a.stage, a.stalled, a.severity) == ("quarantined", "all", True, "critical")
    assert a.workers == ["gpu-1"] and a.since == NOW - 30
    assert "4 queued combined jobs" in a.message and "the only worker" in a.message
    assert "gpu-1 (quarantined: 3 device failures in a row)" in a.message


def test_every_disk_full_is_disk_paused_and_a_mix_is_stalled() -> None:
    full = [row(f"w{i}", "paused", reason="scratch full", since=NOW - i) for i in range(2)]
    (a,) = check({"all": 1}, full)
    assert a.kind == "disk_paused" and a.stalled and "all 2 workers" in a.message
    assert a.since == NOW  # when the last of them went out
    mix = [row("q", "quarantined"), row("p", "paused"), row("d", "draining")]
    (b,) = check({"all": 3}, mix)
    assert b.kind == "stalled" and b.stalled and b.workers == ["q", "p", "d"]
    (c,) = check({"all": 3}, [row("d", "draining"), row("s", "stopping")])
    assert c.kind == "draining" and c.stalled


def test_workers_of_another_stage_do_not_count() -> None:
    renderers = [row("r1", stages="render"), row("r2", "working", stages="render")]
    (a,) = check({"simulate": 2, "render": 5}, renderers)
    assert (a.kind, a.stage, a.stalled) == ("no_workers", "simulate", True)
    assert "alive for other stages: r1 (--stages render), r2 (--stages render)" in a.message
    # A render worker takes combined jobs too; a simulation worker does not.
    assert check({"all": 1}, renderers) == []
    (b,) = check({"all": 1}, [row("s1", stages="simulate")])
    assert b.kind == "no_workers" and b.stage == "all"
    sim_ok = [row("s1", stages="simulate"), row("r1", "quarantined", stages="render")]
    (c,) = check({"simulate": 1, "render": 1}, sim_ok)
    assert (c.kind, c.stage) == ("quarantined", "render")


def test_a_silent_worker_says_since_when() -> None:
    gone = row("w1", alive=False, age=25.0)
    (a,) = check({"all": 1}, [gone])
    assert a.kind == "no_workers" and "silent: w1" in a.message
    assert a.since == pytest.approx(NOW - 25.0 + LEASE)


def test_one_worker_out_of_two_is_a_warning_not_a_stall() -> None:
    (a,) = check({"all": 4}, [row("ok", "working"), row("sick", "quarantined", reason="x")])
    assert (a.kind, a.stalled, a.severity) == ("quarantined", False, "warning")
    assert "1 of 2 still take" in a.message
    assert check({}, [row("sick", "quarantined")]) == []  # nothing queued, nothing to say


def test_idle_with_a_queue_after_several_leases() -> None:
    idle = [row("w1"), row("w2")]
    long_ago = NOW - STALL_AFTER_LEASES * LEASE - 1
    (a,) = check({"all": 3}, idle, last_claim_at=long_ago, queued_since=long_ago - 100)
    assert (a.kind, a.stage, a.stalled) == ("idle_with_queue", "any", True)
    assert a.since == long_ago and "w1, w2" in a.message
    recent = NOW - LEASE
    assert check({"all": 3}, idle, last_claim_at=recent, queued_since=long_ago) == []
    # Jobs that were queued only a moment ago are not idle yet, however old the claim.
    assert check({"all": 3}, idle, last_claim_at=long_ago, queued_since=recent) == []
    assert check({"all": 3}, idle, running=1, last_claim_at=long_ago, queued_since=long_ago) == []
    assert check({"all": 3}, idle, claimable=0, last_claim_at=long_ago, queued_since=long_ago) == []
    # Never claimed: the queue's age alone.
    (b,) = check({"all": 3}, idle, queued_since=long_ago)
    assert "nothing claimed yet" in b.message


# --- through the ledger -----------------------------------------------------------------------

pytest_redis = pytest.mark.redis
RUN = "stall"


def _run(out: Path, *, split: bool = False) -> RunSettings:
    return RunSettings(name=RUN, dataset_root=Path("/d"), smpl_dir=Path("/m"),
                       output_root=out, split_stages=split)  # fmt: skip


def _status(server: EmbeddedRedis, *args: str) -> tuple[int, str]:
    res = CliRunner().invoke(app, ["status", "--redis", server.url, *args], env={"COLUMNS": "220"})
    return res.exit_code, res.stdout


@pytest_redis
def test_status_metrics_and_overview_show_a_split_run_nobody_can_simulate(
    server: EmbeddedRedis, r: redis.Redis, tmp_path: Path
) -> None:
    led = Ledger(r, FarmSettings())
    run = _run(tmp_path / "out", split=True)
    led.create_run(run)
    led.add_jobs([make_job(run, "train", "seqA", 0, 48 * i, 48 * i + 40, 400)
                  for i in range(3)], enqueue=True)  # fmt: skip
    led.register_worker("render-1", {"host": "h", "stages": "render"})
    code, out = _status(server, "--json")
    assert code == 0, out
    (a,) = json.loads(out)["alerts"]
    assert (a["kind"], a["stage"], a["stalled"]) == ("no_workers", "simulate", True)
    assert "3 queued simulate jobs" in a["message"] and "render-1" in a["message"]
    code, out = _status(server, "--no-sequences")
    flat = " ".join(out.split())
    assert code == 0 and "! stalled (no_workers): 3 queued simulate jobs" in flat, out
    assert flat.index("! stalled (no_workers)") < flat.index("by split") and "stalled" in flat

    conn = connect(server.url, settings=FarmSettings())
    try:
        with TestClient(
            create_app(Dashboard(conn=conn, token="t" * 32)), base_url="http://localhost"
        ) as client:
            fams = {f.name: f for f in text_string_to_metric_families(client.get("/metrics").text)}
            stalled = {s.labels["stage"]: s.value for s in fams["farm_run_stalled"].samples}
            assert stalled == {"simulate": 1.0, "render": 0.0}
            kinds = {s.labels["kind"]: s.value for s in fams["farm_alerts"].samples}
            assert kinds["no_workers"] == 1.0 and kinds["quarantined"] == 0.0
            html = client.get(f"/runs/{RUN}/partial/overview").text
            assert 'id="alerts"' in html and 'data-alert="no_workers"' in html

            # A simulation worker comes: nothing is stalled any more.
            led.register_worker("sim-1", {"host": "h", "stages": "simulate"})
            assert json.loads(_status(server, "--json")[1])["alerts"] == []
            html = client.get(f"/runs/{RUN}/partial/overview").text
            assert 'id="alerts"' not in html
            # It quarantines itself: stalled again, named.
            led.set_worker_fields("sim-1", state="quarantined", state_reason="3 device failures",
                                  state_since=int(time.time() * 1000))  # fmt: skip
            (a,) = json.loads(_status(server, "--json")[1])["alerts"]
            assert a["kind"] == "quarantined" and a["workers"] == ["sim-1"] and a["since"]
            # A run paused by an operator waits on purpose: no alert.
            led.pause_run(RUN, who="op")
            assert json.loads(_status(server, "--json")[1])["alerts"] == []
    finally:
        conn.close()


@pytest_redis
def test_a_finished_runs_throughput_stays_put_and_its_fragment_answers_304(
    server: EmbeddedRedis, r: redis.Redis, tmp_path: Path
) -> None:
    led = Ledger(r, FarmSettings())
    run = _run(tmp_path / "out")
    led.create_run(run)
    ids = led.add_jobs([make_job(run, "train", "seqA", 0, 48 * i, 48 * i + 40, 400)
                        for i in range(3)], enqueue=True)  # fmt: skip
    for job in ids:
        tok = uuid.uuid4().hex
        assert led.claim(job, "w", tok).ok
        assert led.complete(job, tok, {"frames_done": 40})[0]
        time.sleep(0.2)
    tracker = RunTracker(led, RUN)
    first = overview(tracker)
    assert first.done and first.throughput.frames == 120
    time.sleep(1.2)
    later = overview(tracker)
    assert later.throughput == first.throughput, "a finished run's rate must not decay"
    assert overview_by_scan(RunTracker(led, RUN)).throughput == first.throughput
    # The window ends at the last job: about the 0.4 s the three completions took.
    assert first.throughput.window_s < 5.0
    conn = connect(server.url, settings=FarmSettings())
    try:
        with TestClient(
            create_app(Dashboard(conn=conn, token="t" * 32)), base_url="http://localhost"
        ) as client:
            res = client.get(f"/runs/{RUN}/partial/overview")
            assert res.status_code == 200
            time.sleep(1.1)
            again = client.get(
                f"/runs/{RUN}/partial/overview", headers={"If-None-Match": res.headers["etag"]}
            )
            assert again.status_code == 304
    finally:
        conn.close()
