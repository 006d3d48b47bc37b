"""Celery's main process dying on its own (SIGKILL of it alone, mid-job): ``farm
worker`` stops what is left of its pool (the job is handed back), starts a new Celery
after a back-off and the job completes; deaths that come too fast make it give up.
Real Redis, a real ``farm worker``, a real job.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

import psutil
import pytest
from farm_testing import redis_and_worker, solo_job, solo_run, wait_for, wait_rendering
from farm_testing import submit as submit_run_on

from farm.sample import SampleInfo
from farm.scheduler.ledger import JobState
from farm.util.crash_budget import CrashBudget

pytestmark = [pytest.mark.redis]


def _zombie(p: psutil.Process) -> bool:
    try:
        return p.status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def test_the_budget_backs_off_and_gives_up_when_deaths_come_too_fast() -> None:
    now = [0.0]
    budget = CrashBudget(max_deaths=3, window_s=100.0, first_delay_s=1.0, max_delay_s=3.0,
                         clock=lambda: now[0])  # fmt: skip
    assert [budget.death(), budget.death(), budget.death()] == [1.0, 2.0, 3.0]
    assert budget.death() is None  # a fourth within the window
    now[0] = 500.0  # long after: the window has forgotten them
    assert budget.death() == 1.0 and budget.total == 5


@pytest.mark.blender
def test_a_killed_celery_main_process_is_replaced_and_its_job_completes(
    sample60: SampleInfo, tmp_path: Path
) -> None:
    with redis_and_worker(tmp_path, "phoenix-w") as (srv, led, w):
        submit_run_on(srv.url, solo_run("phoenix", sample60, tmp_path / "out", frame_limit=12))
        job = solo_job("phoenix")
        wait_rendering(led, job, 300, w.log_path)
        old = int(led.worker_fields("phoenix-w")["celery_pid"])
        pool = psutil.Process(old).children(recursive=True)
        blender = [p for p in pool if "blender_jobs" in " ".join(p.cmdline())]
        assert blender, pool
        os.kill(old, signal.SIGKILL)  # Celery's main process alone
        wait_for(
            lambda: (pid := led.worker_fields("phoenix-w").get("celery_pid")) and int(pid) != old,
            120,
            f"a new Celery main process (log {w.log_path})",
        )
        done = wait_for(lambda: (r := led.job(job)) and r.terminal and r, 400,
                        f"the job (log {w.log_path})")  # fmt: skip
        fields = led.worker_fields("phoenix-w")
        att = led.attempts(job)
        alive = w.proc.poll() is None
        # A zombie has exited (its new parent, init here, reaps it when it will).
        orphans = [p for p in pool if p.is_running() and not _zombie(p)]
    log = Path(w.log_path).read_text(errors="replace")
    assert alive, log[-3000:]
    assert "Celery's main process died" in log
    assert fields["celery_deaths"] == "1", fields
    assert not orphans, orphans  # the old pool and its Blender are gone
    assert done.state is JobState.SUCCEEDED, log[-3000:]  # type: ignore[attr-defined]
    assert done.content_failures == 0, done  # type: ignore[attr-defined]
    assert att[-1].outcome == "succeeded" and len(att) <= 2, att
