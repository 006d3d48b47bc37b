"""Pausing and resuming a run, with a real worker: a paused run's jobs are not started
(their messages are dropped), ``farm status`` says who paused it, and ``farm resume``
publishes its queued jobs again so the worker renders them."""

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
    blender_processes,
    solo_job,
    solo_run,
    stop_workers,
    submit,
    wait_for,
    wait_rendering,
)

from farm.broker.embedded_redis import EmbeddedRedis
from farm.local.run import start_local_worker
from farm.sample import SampleInfo
from farm.scheduler.ledger import JobState

pytestmark = [pytest.mark.redis, pytest.mark.blender]


def _farm(url: str, *args: str) -> subprocess.CompletedProcess[str]:
    farm = str(Path(sys.executable).parent / "farm")
    return subprocess.run(
        [farm, *args, "--redis", url], capture_output=True, text=True, check=False,
        env={**os.environ, "COLUMNS": "200"},
    )  # fmt: skip


def test_a_paused_run_starts_nothing_until_it_is_resumed(
    tmp_path: Path, sample60: SampleInfo
) -> None:
    srv = EmbeddedRedis(tmp_path / "redis").start()
    run = solo_run("ctl", sample60, tmp_path / "out")
    job = solo_job("ctl")
    w = None
    try:
        missing = _farm(srv.url, "pause", "--run", "ctl", "--by", "erin")
        assert missing.returncode != 0 and "ctl" in missing.stderr, missing  # no such run yet
        led = submit(srv.url, run)
        res = _farm(srv.url, "pause", "--run", "ctl", "--by", "erin")
        assert res.returncode == 0 and "paused" in res.stdout, res.stderr
        w = start_local_worker(srv.url, "ctl-w", FAST, tmp_path / "logs")
        wait_for(lambda: any(x.name == "ctl-w" for x in led.workers()), 120, "the worker")
        # The message reaches the worker, which drops it: the job stays queued, unstarted.
        wait_for(
            lambda: any(e.type == "dropped" for e in led.job_events("ctl", job)), 60, "the drop"
        )
        time.sleep(FAST.reconcile_interval_s * 2)  # reconciliation does not re-send it
        rec = led.job(job)
        assert rec is not None and rec.state is JobState.QUEUED and rec.attempts == 0, rec
        st = json.loads(_farm(srv.url, "status", "--run", "ctl", "--json").stdout)
        assert st["paused_by"] == "erin" and st["paused_at"]
        table = _farm(srv.url, "status", "--run", "ctl").stdout
        assert "paused by erin" in " ".join(table.split()), table
        res = _farm(srv.url, "resume", "--run", "ctl", "--by", "erin", "--json")
        assert res.returncode == 0, res.stderr
        assert json.loads(res.stdout) == {
            "run": "ctl", "was_paused": True, "published": 1, "by": "erin",
        }  # fmt: skip
        done = wait_for(
            lambda: (r := led.job(job)) and r.state is JobState.SUCCEEDED and r,
            300,
            f"the resumed job (log {w.log_path})",
        )
        assert done.attempts == 1  # type: ignore[union-attr]
        assert (
            json.loads(_farm(srv.url, "status", "--run", "ctl", "--json").stdout)["paused_by"]
            is None
        )
    finally:
        stop_workers(w)
        srv.close()


def test_a_cancelled_running_job_stops_at_once_and_can_be_requeued(
    tmp_path: Path, sample60: SampleInfo
) -> None:
    srv = EmbeddedRedis(tmp_path / "redis").start()
    out = tmp_path / "out"
    led = submit(srv.url, solo_run("cx", sample60, out, frame_limit=24))
    job = solo_job("cx")
    w = start_local_worker(srv.url, "cx-w", FAST, tmp_path / "logs")
    try:
        rec = wait_rendering(led, job, 300, w.log_path)
        token = rec.token  # type: ignore[union-attr]
        assert blender_processes(token)
        res = _farm(srv.url, "cancel", job, "--by", "frank", "--json")
        assert res.returncode == 0, res.stderr
        assert json.loads(res.stdout) == {
            "job": job, "previous_state": "running", "state": "failed", "by": "frank",
        }  # fmt: skip
        cancelled_at = time.monotonic()
        wait_for(lambda: not blender_processes(token), 30, "the worker to kill Blender")
        stopped_s = time.monotonic() - cancelled_at
        time.sleep(FAST.heartbeat_interval_s * 2)
        after = led.job(job)
        assert after is not None and after.state is JobState.FAILED
        assert after.failure_class == "cancelled" and "frank" in after.message
        assert not (out / "train" / "outdoors_solo_00" / "outdoors_solo_00_s0_f00000").exists()
        assert led.attempts(job)[-1].outcome == "cancelled"
        # Re-queued, it renders from the start and finishes.
        res = _farm(srv.url, "requeue", job, "--clear", "--by", "frank")
        assert res.returncode == 0, res.stderr
        done = wait_for(
            lambda: (r := led.job(job)) and r.state is JobState.SUCCEEDED and r,
            300,
            f"the re-queued job (log {w.log_path})",
        )
        assert done.failure_class is None  # type: ignore[union-attr]
    finally:
        stop_workers(w)
        srv.close()
    assert stopped_s < FAST.heartbeat_interval_s + 15, stopped_s
