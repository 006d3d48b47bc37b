"""A worker stopped with SIGTERM hands its job back at once.

Real parts throughout: a Redis server, two ``farm worker`` processes (Celery prefork
workers), Blender jobs with tiny settings. The lease is ten minutes, and the periodic
re-publishing of queued jobs is as slow, so only the stopped worker's release (its
attempt token handed back through the ledger, the job published again) can explain a
second worker finishing the job within seconds. SIGTERM goes to ``farm worker`` itself,
as ``docker stop`` (through tini) and the kubelet send it.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest
from farm_testing import (
    LONG,
    blender_processes,
    solo_job,
    solo_run,
    stop_workers,
    submit,
    verify_checksums,
    wait_for,
    wait_rendering,
)

from farm.broker.embedded_redis import EmbeddedRedis
from farm.local.run import start_local_worker
from farm.sample import SampleInfo
from farm.scheduler.ledger import JobState
from farm.storage.layout import STAGING, read_manifest
from farm.storage.paths import attempt_dir_under

pytestmark = [pytest.mark.redis, pytest.mark.blender]

#: A stopped worker must hand its job back well inside this (the images allow 60 s).
STOP_WITHIN_S = 60.0


def test_sigterm_mid_job_releases_it_and_another_worker_finishes_it_at_once(
    sample60: SampleInfo, redis_server: EmbeddedRedis, tmp_path: Path
) -> None:
    srv = redis_server
    out = tmp_path / "out"
    run = solo_run("term", sample60, out, frame_limit=16)
    job = solo_job("term")
    led = submit(srv.url, run, LONG)
    logs = tmp_path / "logs"
    a = start_local_worker(srv.url, "term-a", LONG, logs)
    b = None
    try:
        rec = wait_rendering(led, job, 180, a.log_path)
        token_a = rec.token  # type: ignore[union-attr]
        assert rec.owner.startswith("term-a:")  # type: ignore[union-attr]
        assert rec.frames_done < 16, "the job must still be rendering when A is stopped"  # type: ignore[union-attr]
        assert rec.lease_deadline - time.time() > 500  # type: ignore[operator, union-attr]
        assert blender_processes(token_a), "A's Blender process should be running"
        # B is up and idle before A is stopped: the job can only reach it by a release.
        b = start_local_worker(srv.url, "term-b", LONG, logs)
        wait_for(lambda: any(w.name == "term-b" for w in led.workers()), 60, "worker B to register")

        stopped_at = time.time()
        os.kill(a.proc.pid, signal.SIGTERM)
        rc = a.proc.wait(timeout=STOP_WITHIN_S)
        a_exit_s = time.time() - stopped_at
        assert not blender_processes(token_a), "A's Blender process outlived the stop"

        after = led.job(job)
        assert after is not None and after.token != token_a
        done = wait_for(
            lambda: (r := led.job(job)) and r.state is JobState.SUCCEEDED and r,
            240,
            f"worker B to finish the job (log {b.log_path})",
        )
        finished_s = time.time() - stopped_at
        wait_for(lambda: led.summary("term").done, 240, "the follow-up job")
        att = led.attempts(job)
        events = led.job_events("term", job)
        workers_left = {w.name for w in led.workers()}
    finally:
        stop_workers(b, a)

    assert rc == 0, a.log_path.read_text()[-3000:]
    assert a_exit_s < STOP_WITHIN_S
    assert "term-a" not in workers_left  # A left the worker registry on its way out
    # The ledger: A's attempt was handed back (infrastructure, no cap used), B's finished.
    assert len(att) == 2, att
    first, second = att
    assert (first.outcome, first.infrastructure, first.token) == ("released", True, token_a)
    assert first.worker.startswith("term-a:") and "SIGTERM" in first.message
    assert second.outcome == "succeeded" and second.worker.startswith("term-b:")
    assert done.content_failures == 0 and done.infra_failures == 0  # type: ignore[union-attr]
    # Picked up at once, not when the 600 s lease would have run out.
    assert first.ended_at is not None and first.ended_at - stopped_at < STOP_WITHIN_S
    assert second.started_at - first.ended_at < 30.0
    assert finished_s < LONG.lease_s / 4
    types = [e.type for e in events]
    assert types.count("released") == 1 and types.count("succeeded") == 1
    assert "lost" not in types  # the reaper never saw an expired lease
    # Nothing of A's attempt is left: no staging, no work dir; the video is complete, once.
    staging = out / STAGING
    assert not staging.exists() or list(staging.iterdir()) == []
    a_work = attempt_dir_under(
        run.work_root(), "train", "outdoors_solo_00_s0_f00000", first.n, token_a
    )
    assert not a_work.exists()
    video = Path(done.output)  # type: ignore[union-attr]
    assert verify_checksums(video) == []
    m = read_manifest(video)
    assert [f.frame for f in m.frames] == list(range(16))
    assert second.token in m.attempt and token_a not in m.attempt
    assert sorted(p.parent for p in out.glob("train/outdoors_solo_00/*/meta.json")) == sorted(
        Path(r.output) for r in led.jobs(list(led.iter_jobs("term")))
    )
    log_a = a.log_path.read_text()
    assert "handing the current job back" in log_a
