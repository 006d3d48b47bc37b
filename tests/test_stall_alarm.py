"""A real farm that stalls: the only ``farm worker`` quarantines itself (its device
fails job after job through the drill hook ``FARM_INJECT_DEVICE_FAULT``) with jobs
queued. ``farm status --json`` must have a stalled alert naming it within one lease,
and an open overview page must show the banner without a reload (Debian's Chromium,
Playwright). The screenshot goes to ``screenshots/overview-stalled.png`` under the
directory pytest runs in (not committed).
"""

from __future__ import annotations

import json
import os
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from farm_testing import (
    FAST,
    SOLO,
    solo_run,
    start_dashboard,
    stop_workers,
    submit,
    wait_dashboard_answers,
    wait_for,
)
from typer.testing import CliRunner

from farm.broker.embedded_redis import EmbeddedRedis
from farm.cli import app
from farm.local.run import LocalWorker, start_local_worker
from farm.scheduler.ledger import JobState, Ledger

pytestmark = [pytest.mark.redis, pytest.mark.blender]

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run"]
TOKEN = "test-token-" + uuid.uuid4().hex
RUN = "stalls"
WORKER = "sick-gpu"


@dataclass
class Farm:
    redis_url: str
    dashboard_url: str
    led: Ledger
    worker: LocalWorker

    def quarantined_at(self) -> float | None:
        f = self.led.worker_fields(WORKER)
        if f.get("state") != "quarantined":
            return None
        return int(f["state_since"]) / 1000.0


@pytest.fixture(scope="module")
def farm(sample_root, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Farm]:
    """Redis, ``farm dashboard``, a run of two sequences queued, and one worker whose
    device fails from the start (the probe is off, as in every FAST worker)."""
    tmp = tmp_path_factory.mktemp("stall")
    fault = tmp / "gpu-fell-off-the-bus"
    fault.touch()
    srv = EmbeddedRedis(tmp / "redis").start()
    log = tmp / "dashboard.log"
    proc, url = start_dashboard(["--redis", srv.url], TOKEN, log, FAST.as_env())
    worker = None
    try:
        wait_dashboard_answers(proc, url + "/login", log)
        run = solo_run(RUN, sample_root, tmp / "out", sequences=(SOLO, "courtyard_pair_00"))
        led = submit(srv.url, run, FAST)
        assert len(led.state_members(RUN, JobState.QUEUED)) >= 4
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("FARM_INJECT_DEVICE_FAULT", str(fault))
            worker = start_local_worker(srv.url, WORKER, FAST, tmp / "logs")
        yield Farm(srv.url, url, led, worker)
    finally:
        stop_workers(worker)
        proc.terminate()
        proc.wait(timeout=60)
        srv.close()


def _quarantine(farm: Farm) -> float:
    return wait_for(  # type: ignore[return-value]
        farm.quarantined_at, 300, f"the worker to quarantine itself (log {farm.worker.log_path})"
    )


def test_status_json_has_the_stalled_alert_within_one_lease(farm: Farm) -> None:
    _quarantine(farm)
    seen = time.monotonic()
    env = {**FAST.as_env(), "COLUMNS": "200"}
    res = CliRunner().invoke(app, ["status", "--json", "--redis", farm.redis_url], env=env)
    took = time.monotonic() - seen
    assert res.exit_code == 0, res.stdout + res.stderr
    st = json.loads(res.stdout)
    assert took < FAST.lease_s, f"the alert took {took:.1f} s, more than a lease"
    # Yesterday's blind spot: the worker is alive, so nobody_working says nothing.
    assert st["nobody_working"] is False
    assert [w["state"] for w in st["workers"]] == ["quarantined"]
    assert st["by_state"]["queued"] >= 4
    (alert,) = st["alerts"]
    assert alert["stalled"] is True and alert["kind"] == "quarantined"
    assert alert["stage"] == "all" and alert["workers"] == [WORKER]
    assert WORKER in alert["message"] and "device failures in a row" in alert["message"]
    assert alert["since"] == pytest.approx(farm.quarantined_at(), abs=0.01)
    table = CliRunner().invoke(
        app, ["status", "--redis", farm.redis_url, "--no-sequences"], env={"COLUMNS": "200"}
    )
    flat = " ".join(table.stdout.split())
    queued = st["by_state"]["queued"]
    head = f"! stalled (quarantined): {queued} queued combined jobs and the only worker"
    assert flat.startswith(f"{head} that takes them cannot: {WORKER}"), table.stdout


@pytest.mark.browser
def test_an_open_overview_shows_the_stall_banner_without_a_reload(farm: Farm) -> None:
    from playwright.sync_api import sync_playwright

    errors: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            ctx = browser.new_context(viewport={"width": 1280, "height": 900})
            page = ctx.new_page()
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(f"{farm.dashboard_url}/login?token={TOKEN}")
            page.goto(f"{farm.dashboard_url}/runs/{RUN}")
            page.evaluate("window.__notReloaded = true")
            _quarantine(farm)
            banner = page.locator('#alerts [data-alert="quarantined"]')
            banner.wait_for(timeout=30_000)
            text = banner.inner_text()
            assert "Stalled" in text and WORKER in text and "device failures" in text, text
            assert page.evaluate("window.__notReloaded") is True, "the page was reloaded"
            assert page.locator("[data-count=eta]").inner_text() == "stalled"
            assert "1" in page.locator("[data-count=workers-alive]").inner_text()
            shots = Path(os.getcwd()) / "screenshots"
            shots.mkdir(exist_ok=True)
            page.screenshot(path=str(shots / "overview-stalled.png"), full_page=False)
        finally:
            browser.close()
    assert not errors, errors
