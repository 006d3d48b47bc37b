"""The dashboard following a real run as it happens, in Debian's Chromium (Playwright).

A real redis-server, a real ``farm dashboard`` process, a run of the sample submitted
into the ledger and, once the pages are open, a real ``farm worker`` (Celery prefork,
Blender with tiny settings). Nothing on the pages is reloaded: every check below is
made on pages opened before the worker started, kept open (a marker set in each page's
window must still be there at the end).

- With queued jobs and no worker, the overview warns that nobody is working; the
  warning goes when the worker registers.
- The jobs, review and workers pages follow the run: rows change state, the review
  page's counts and cards grow, the worker's row shows its jobs done.
- Pause and resume from the overview's buttons: a paused run starts nothing (the
  ledger says so and its queued jobs stay queued), resumed it goes on.
- Cancel of a running job from its page: Blender is gone, the job is failed as
  ``cancelled``; re-queued from the same page it renders and succeeds.
- The priority select, used while the run is paused, makes it urgent: the jobs that
  resuming publishes go out with the urgent priority.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from farm_testing import (
    FAST,
    blender_processes,
    small_run,
    start_dashboard,
    stop_workers,
    wait_dashboard_answers,
    wait_for,
)

from farm.broker.embedded_redis import EmbeddedRedis
from farm.local.run import start_local_worker
from farm.scheduler.connection import connect
from farm.scheduler.ledger import JobState
from farm.scheduler.submit import submit_run

pytestmark = [pytest.mark.redis, pytest.mark.blender, pytest.mark.browser]

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run"]
TOKEN = "test-token-" + uuid.uuid4().hex
RUN = "live"
SCREENSHOTS = Path(__file__).resolve().parents[1] / "test-artifacts" / "screenshots"


@pytest.fixture
def dashboard(tmp_path: Path) -> Iterator[tuple[str, str]]:
    """A redis-server and ``farm dashboard --redis URL`` on it: (dashboard URL, Redis URL)."""
    srv = EmbeddedRedis(tmp_path / "redis").start()
    log = tmp_path / "dashboard.log"
    proc, url = start_dashboard(["--redis", srv.url], TOKEN, log, FAST.as_env())
    try:
        wait_dashboard_answers(proc, url + "/login", log)
        yield url, srv.url
    finally:
        proc.terminate()
        proc.wait(timeout=60)
        srv.close()


@pytest.mark.slow
def test_the_pages_follow_a_real_run_and_control_it(
    sample_root, dashboard: tuple[str, str], tmp_path: Path
) -> None:
    from playwright.sync_api import sync_playwright

    url, redis_url = dashboard
    conn = connect(redis_url, settings=FAST)
    led = conn.ledger
    run = small_run(
        RUN, sample_root.dataset_root, sample_root.smpl_dir, tmp_path / "out",
        frame_limit=8, resolution_scale=0.5,
    )  # fmt: skip
    submit_run(led, run, conn.publisher)
    ids = sorted(i for i, _ in led.state_members(RUN, JobState.QUEUED))
    assert len(ids) >= 4
    worker = None
    errors: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        ctx = browser.new_context(viewport={"width": 1440, "height": 1000})
        ctx.on("weberror", lambda e: errors.append(str(e.error)))

        def open_page(path: str):  # noqa: ANN202 - a playwright Page
            pg = ctx.new_page()
            pg.on("pageerror", lambda exc: errors.append(f"{path}: {exc}"))
            pg.on("dialog", lambda d: d.accept())  # the cancel's "are you sure?"
            pg.goto(url + path)
            pg.evaluate("window.__notReloaded = true")
            return pg

        try:
            first = ctx.new_page()
            first.goto(f"{url}/login?token={TOKEN}")
            first.close()
            overview = open_page(f"/runs/{RUN}")
            jobs = open_page(f"/runs/{RUN}/jobs")
            review = open_page(f"/runs/{RUN}/review")
            workers = open_page(f"/workers?run={RUN}")

            # Nobody is working yet, and the pages say so.
            assert overview.locator("#nobody-working").is_visible()
            assert "no live worker" in overview.locator("[data-count=eta]").inner_text()
            assert "no workers registered" in workers.locator("#workers").inner_text()
            assert review.locator('[data-view="review"]').inner_text() == "0"

            worker = start_local_worker(redis_url, "live-w", FAST, tmp_path / "logs")
            overview.locator("#nobody-working").wait_for(state="detached", timeout=120_000)
            workers.locator('#workers tr[data-worker="live-w"]').wait_for(timeout=60_000)

            # The jobs page follows the first job through running to succeeded.
            row = jobs.locator(f'tr[data-job="{ids[0]}"]')
            jobs.wait_for_function(
                "id => ['running', 'succeeded'].includes("
                "document.querySelector(`tr[data-job=\"${id}\"]`).dataset.state)",
                arg=ids[0], timeout=180_000,
            )  # fmt: skip
            done = wait_for(
                lambda: led.counts(RUN).get("succeeded", 0) >= 1, 300, "a first finished job"
            )
            assert done
            first_done = next(
                i for i in ids if led.state(i) is JobState.SUCCEEDED
            )  # not necessarily ids[0]: jobs go in publish order
            jobs.locator(f'tr[data-job="{first_done}"][data-state="succeeded"]').wait_for(
                timeout=30_000
            )
            assert row.count() == 1
            # The review page: its "to review" count and its cards grow.
            review.locator(f'.vcard[data-job="{first_done}"]').wait_for(timeout=30_000)
            assert int(review.locator('[data-view="review"]').inner_text()) >= 1
            # The workers page: the worker's jobs done.
            workers.wait_for_function(
                "() => Number(document.querySelector("
                "'#workers tr[data-worker=\"live-w\"] .jobs-done').textContent) >= 1",
                timeout=60_000,
            )  # fmt: skip

            # Pause from the overview: nothing new starts.
            overview.fill("#reviewer", "pia")
            overview.click('[data-run-action="pause"]')
            overview.locator("#run-paused").wait_for(timeout=30_000)
            assert led.run_paused(RUN)[0] == "pia"  # type: ignore[index]
            wait_for(lambda: led.counts(RUN).get("running", 0) == 0, 300, "running jobs to end")
            queued = led.counts(RUN).get("queued", 0)
            assert queued >= 1, led.counts(RUN)
            time.sleep(FAST.reconcile_interval_s * 2)  # the dropped messages are not re-sent
            assert led.counts(RUN).get("queued", 0) == queued
            assert led.counts(RUN).get("running", 0) == 0
            _shot(overview, "live_overview_paused")

            # While paused, the run is made urgent: what resuming publishes goes urgent.
            overview.select_option("#priority-select", "urgent")
            wait_for(lambda: led.run_priority(RUN).value == "urgent", 30, "the priority")
            overview.locator("#run-priority", has_text="urgent").wait_for(timeout=30_000)
            assert set(led.broker_priorities(ids)) == {0}
            assert led.run_priority_set_by(RUN)[0] == "pia"  # type: ignore[index]

            # Resume: the run goes on. Cancel the next job that runs, from its page.
            overview.click('[data-run-action="resume"]')
            overview.locator("#run-paused").wait_for(state="detached", timeout=30_000)
            assert led.run_paused(RUN) is None
            rec = wait_for(
                lambda: next(
                    (r for r in led.jobs(ids) if r.state is JobState.RUNNING and r.token), None
                ),
                300,
                "a job to start after resume",
                poll=0.05,
            )
            target, token = rec.id, rec.token  # type: ignore[union-attr]
            wait_for(lambda: blender_processes(token), 60, "its Blender", poll=0.05)
            job_page = open_page(f"/job/{target}")
            job_page.fill("#reviewer", "pia")
            job_page.click('#job-actions [data-action="cancel"]')
            wait_for(lambda: not blender_processes(token), 60, "the worker to kill Blender")
            after = wait_for(
                lambda: (r := led.job(target)) and r.state is JobState.FAILED and r,
                60,
                "the cancelled job",
            )
            assert after.failure_class == "cancelled" and "pia" in after.message  # type: ignore[union-attr]
            job_page.wait_for_load_state()
            job_page.locator("h1 .badge.st-failed").wait_for(timeout=30_000)
            # Re-queued from the same page, it renders and succeeds.
            job_page.click('#job-actions [data-action="requeue"]')
            wait_for(
                lambda: led.state(target) is JobState.SUCCEEDED,
                300,
                f"the re-queued job (log {worker.log_path})",
            )
            assert led.attempts(target)[0].outcome == "cancelled"
            wait_for(lambda: all(led.state(i) is JobState.SUCCEEDED for i in ids), 600, "the run")
            # The pages show the end without a reload.
            overview.locator("#summary [data-state=succeeded]", has_text=str(len(ids))).wait_for(
                timeout=30_000
            )
            jobs.locator('tr.nav-item[data-state="succeeded"]').nth(len(ids) - 1).wait_for(
                timeout=30_000
            )
            review.locator('[data-view="review"]', has_text=str(len(ids))).wait_for(timeout=30_000)
            for pg in (overview, jobs, review, workers):
                assert pg.evaluate("window.__notReloaded === true"), pg.url
            _shot(jobs, "live_jobs_done")
            _shot(review, "live_review_done")
            _shot(workers, "live_workers")
        finally:
            browser.close()
            stop_workers(worker)
            conn.close()
    assert errors == [], f"JavaScript errors on the pages: {errors}"


def _shot(pg, name: str) -> None:  # noqa: ANN001 - a playwright Page
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    pg.screenshot(path=str(SCREENSHOTS / f"{name}.png"), full_page=True)
