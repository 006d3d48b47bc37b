"""An operator's control of workers (``farm workers``, the dashboard's workers page):
drain, resume and stop one worker by name, through its control key in the ledger.

Real parts: a Redis server, ``farm worker`` processes (Celery prefork workers) with
Blender jobs of tiny settings, the ``farm`` command as a subprocess, the dashboard app
over HTTP with its token.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from farm_testing import (
    FAST,
    LONG,
    SOLO,
    solo_job,
    solo_run,
    stop_workers,
    submit,
    wait_for,
    wait_rendering,
)
from fastapi.testclient import TestClient

from farm.broker.embedded_redis import EmbeddedRedis
from farm.dashboard.app import Dashboard, create_app
from farm.local.run import start_local_worker
from farm.operator.workers import command_worker, worker_statuses
from farm.sample import SampleInfo
from farm.scheduler.connection import connect
from farm.scheduler.ledger import JobState, Ledger, WorkerCommand

pytestmark = pytest.mark.redis


def _farm(url: str, *args: str) -> subprocess.CompletedProcess[str]:
    farm = str(Path(sys.executable).parent / "farm")
    return subprocess.run(
        [farm, *args, "--redis", url], capture_output=True, text=True, check=False,
        env={**os.environ, "COLUMNS": "200"},
    )  # fmt: skip


def _workers_json(url: str) -> dict:
    res = _farm(url, "workers", "--json")
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


# --- the ledger, the commands and the dashboard, without Blender ----------------------


def test_the_control_record_keeps_the_last_command_and_the_history_every_one(
    redis_server: EmbeddedRedis,
) -> None:
    led = Ledger(redis_server.client(), FAST)
    assert led.worker_control("w1") is None
    before = time.time()
    drained = led.set_worker_control("w1", "drain", who="erin")
    led.set_worker_control("w2", WorkerCommand.STOP, who="frank")
    resumed = led.set_worker_control("w1", WorkerCommand.RESUME, who="gus")
    ctl = led.worker_control("w1")
    assert ctl == resumed and ctl is not None
    assert (ctl.command, ctl.by) == (WorkerCommand.RESUME, "gus")
    assert before - 1 <= drained.at <= ctl.at <= time.time() + 1
    assert led.r.hgetall("bg:ctl:worker:w1")["command"] == "resume"  # an operator's key
    assert [c.command for c in led.worker_controls(["w2", "nobody"]) if c] == ["stop"]
    assert led.worker_controls(["nobody"]) == [None]
    hist = led.worker_control_history()
    assert [(h.worker, h.command.value, h.by) for h in hist] == [
        ("w1", "resume", "gus"), ("w2", "stop", "frank"), ("w1", "drain", "erin"),
    ]  # fmt: skip
    assert [h.by for h in led.worker_control_history(worker="w1")] == ["gus", "erin"]
    with pytest.raises(ValueError):
        led.set_worker_control("w1", "reboot", who="erin")


def test_an_unknown_worker_is_refused_naming_the_known_ones(redis_server: EmbeddedRedis) -> None:
    conn = connect(redis_server.url, settings=FAST)
    try:
        conn.ledger.register_worker("alpha", {"host": "h"})
        conn.ledger.register_worker("beta", {"host": "h"})
        with pytest.raises(LookupError, match="alpha, beta"):
            command_worker(conn, "gamma", "drain", who="erin")
        res = _farm(redis_server.url, "workers", "stop", "gamma", "--by", "erin")
        assert res.returncode != 0 and "no worker 'gamma'" in res.stderr, res
        assert "alpha, beta" in res.stderr
        assert conn.ledger.worker_control("gamma") is None
        res = _farm(redis_server.url, "workers", "drain", "alpha", "--by", "erin", "--json")
        assert res.returncode == 0, res.stderr
        assert json.loads(res.stdout)["by"] == "erin"
        row = next(w for w in worker_statuses(conn.ledger) if w.name == "alpha")
        assert (row.control, row.control_by, row.control_done_at) == ("drain", "erin", None)
        table = _farm(redis_server.url, "workers")
        assert table.returncode == 0 and "drain by erin" in table.stdout, table
        assert "not yet seen" in table.stdout
    finally:
        conn.close()


def test_the_workers_page_has_the_controls_and_they_need_the_token(
    redis_server: EmbeddedRedis,
) -> None:
    conn = connect(redis_server.url, settings=FAST)
    token = "t" * 32
    try:
        conn.ledger.register_worker("w1", {"host": "node7"})
        with TestClient(
            create_app(Dashboard(conn=conn, token=token)), base_url="http://localhost"
        ) as client:
            page = client.get("/workers").text
            assert 'data-worker-action="drain"' in page and 'data-worker-action="stop"' in page
            body = {"worker": "w1", "who": "erin"}
            assert client.post("/api/workers/drain", json=body).status_code == 403
            assert conn.ledger.worker_control("w1") is None
            auth = {"X-Farm-Token": token}
            res = client.post("/api/workers/drain", json=body, headers=auth)
            assert res.status_code == 200 and res.json()["by"] == "erin", res.text
            assert conn.ledger.worker_control("w1").command is WorkerCommand.DRAIN  # type: ignore[union-attr]
            missing = client.post("/api/workers/stop", json={"worker": "w9"}, headers=auth)
            assert missing.status_code == 404 and "w1" in missing.text
            bad = client.post("/api/workers/reboot", json=body, headers=auth)
            assert bad.status_code in (404, 422)
            # The worker acknowledges in its own entry; the page shows who asked.
            conn.ledger.set_worker_fields("w1", state="draining", state_reason="drain asked")
            fragment = client.get("/partial/workers").text
            assert "drain by" in fragment and "erin" in fragment
            assert 'data-worker-action="resume"' in fragment  # draining: resume, not drain
            assert 'id="worker-history"' in fragment
    finally:
        conn.close()


# --- real workers ---------------------------------------------------------------------


@pytest.mark.blender
@pytest.mark.slow
def test_drain_stops_claiming_after_the_current_job_and_resume_claims_again(
    sample60: SampleInfo, redis_server: EmbeddedRedis, tmp_path: Path
) -> None:
    url = redis_server.url
    run = solo_run("drn", sample60, tmp_path / "out", sequences=(SOLO, "courtyard_pair_00"))
    led = submit(url, run)
    w1 = start_local_worker(url, "w1", FAST, tmp_path / "logs")
    try:
        first = wait_for(
            lambda: next((w.current_job for w in led.workers() if w.name == "w1"), None),
            180,
            f"w1 to claim a job (log {w1.log_path})",
        )
        res = _farm(url, "workers", "drain", "w1", "--by", "erin")
        assert res.returncode == 0 and "drain" in res.stdout, res.stderr
        wait_for(
            lambda: (r := led.job(str(first))) and r.state is JobState.SUCCEEDED,
            240,
            f"w1 to finish its current job (log {w1.log_path})",
        )
        # The next message it takes goes back to the queue, unclaimed.
        wait_for(
            lambda: any(
                e.type == "dropped" and "drain" in e.fields.get("reason", "")
                for e in led.events("drn")
            ),
            60,
            f"w1 to hand a message back (log {w1.log_path})",
        )
        time.sleep(4)  # well over a heartbeat: it still claims nothing
        others = [j for j in led.iter_jobs("drn") if j != first]
        recs = led.jobs(others)
        assert recs and all(r.state is JobState.QUEUED for r in recs), recs
        assert all(not led.attempts(j) for j in others)
        listed = _workers_json(url)
        w = next(x for x in listed["workers"] if x["name"] == "w1")
        assert w["state"] == "draining" and w["current_job"] is None, w
        assert (w["control"], w["control_by"]) == ("drain", "erin")
        assert w["control_done_at"] is not None and w["jobs_done"] >= 1

        res = _farm(url, "workers", "resume", "w1", "--by", "frank")
        assert res.returncode == 0, res.stderr
        wait_for(
            lambda: any(a.worker.startswith("w1:") for j in others for a in led.attempts(j)),
            120,
            f"w1 to claim again (log {w1.log_path})",
        )
        # Its claim gate reads the resume at once; the registry shows it by the worker's
        # next beat (a few seconds): the listing is waited for, not read in the same instant.
        w = wait_for(
            lambda: next(
                (
                    x
                    for x in _workers_json(url)["workers"]
                    if x["name"] == "w1" and x["state"] != "draining"
                ),
                None,
            ),  # fmt: skip
            30,
            f"w1's listing to leave draining (log {w1.log_path})",
        )
        assert (w["control"], w["control_by"]) == ("resume", "frank")
        hist = [(h["command"], h["by"]) for h in _workers_json(url)["history"]]
        assert hist[:2] == [("resume", "frank"), ("drain", "erin")]
    finally:
        stop_workers(w1)


@pytest.mark.blender
@pytest.mark.slow
def test_stop_hands_the_running_job_back_and_another_worker_finishes_it(
    sample60: SampleInfo, redis_server: EmbeddedRedis, tmp_path: Path
) -> None:
    url = redis_server.url
    run = solo_run("stp", sample60, tmp_path / "out", frame_limit=16)
    job = solo_job("stp")
    led = submit(url, run, LONG)
    logs = tmp_path / "logs"
    w2 = start_local_worker(url, "w2", LONG, logs)
    w3 = None
    try:
        rec = wait_rendering(led, job, 180, w2.log_path)
        assert rec.owner.startswith("w2:")  # type: ignore[union-attr]
        w3 = start_local_worker(url, "w3", LONG, logs)
        wait_for(lambda: any(w.name == "w3" for w in led.workers()), 60, "w3 to register")
        stopped_at = time.time()
        res = _farm(url, "workers", "stop", "w2", "--by", "erin")
        assert res.returncode == 0, res.stderr
        rc = w2.proc.wait(timeout=90)
        done = wait_for(
            lambda: (r := led.job(job)) and r.state is JobState.SUCCEEDED and r,
            240,
            f"w3 to finish the job (log {w3.log_path})",
        )
        finished_s = time.time() - stopped_at
        att = led.attempts(job)
        left = {w.name for w in led.workers()}
        fields = led.worker_fields("w2")
    finally:
        stop_workers(w3, w2)
    assert rc == 0, w2.log_path.read_text()[-3000:]
    assert "w2" not in left  # it left the registry on its way out
    assert fields["state"] == "stopping" and fields["control_by"] == "erin", fields
    first, second = att
    assert first.outcome == "released" and first.infrastructure and first.worker.startswith("w2:")
    assert second.outcome == "succeeded" and second.worker.startswith("w3:")
    assert done.content_failures == 0  # type: ignore[union-attr]
    assert finished_s < LONG.lease_s / 4  # handed back, not reaped
    assert "farm workers stop, by erin" in w2.log_path.read_text()
    ctl = led.worker_control("w2")
    assert ctl is not None and (ctl.command, ctl.by) == (WorkerCommand.STOP, "erin")
