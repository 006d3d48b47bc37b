"""A dashboard whose ledger stops answering: the error page keeps a logged-in
reviewer's login (no "read-only" badge), and an open overview says since when it is
stale instead of showing the last numbers as current (Debian's Chromium, Playwright).
"""

from __future__ import annotations

import re
import uuid
from pathlib import Path

import pytest
from farm_testing import FAST, start_dashboard, wait_dashboard_answers
from fastapi.testclient import TestClient

from farm.broker.embedded_redis import EmbeddedRedis
from farm.dashboard.app import Dashboard, create_app
from farm.scheduler.connection import connect
from farm.scheduler.ledger import Ledger
from farm.scheduler.plan import RunSettings, make_job

pytestmark = pytest.mark.redis

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run"]
TOKEN = "test-token-" + uuid.uuid4().hex
RUN = "stale"


def _queued_run(led: Ledger, out: Path) -> None:
    run = RunSettings(name=RUN, dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=out)
    led.create_run(run)
    led.add_jobs([make_job(run, "train", "seqA", 0, 48 * i, 48 * i + 40, 400)
                  for i in range(2)], enqueue=True)  # fmt: skip
    led.register_worker("w1", {"host": "h"})


def test_the_503_page_does_not_call_a_logged_in_reviewer_read_only(tmp_path: Path) -> None:
    srv = EmbeddedRedis(tmp_path / "redis").start()
    conn = connect(srv.url, settings=FAST)
    try:
        _queued_run(conn.ledger, tmp_path / "out")
        with TestClient(
            create_app(Dashboard(conn=conn, token=TOKEN)), base_url="http://localhost"
        ) as client:
            assert "read&#8209;only" in client.get(f"/runs/{RUN}").text  # not logged in
            client.get(f"/login?token={TOKEN}", follow_redirects=False)
            assert "read&#8209;only" not in client.get(f"/runs/{RUN}").text
            srv.close()
            res = client.get(f"/runs/{RUN}")
            assert res.status_code == 503, res.text
            assert "does not answer" in res.text
            assert "read&#8209;only" not in res.text and 'id="reviewer"' in res.text
            client.cookies.clear()
            assert "read&#8209;only" in client.get(f"/runs/{RUN}").text
    finally:
        conn.close()
        srv.close()


@pytest.mark.browser
def test_an_open_overview_says_since_when_the_ledger_is_unreachable(tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    srv = EmbeddedRedis(tmp_path / "redis").start()
    log = tmp_path / "dashboard.log"
    proc, url = start_dashboard(["--redis", srv.url], TOKEN, log, FAST.as_env())
    conn = connect(srv.url, settings=FAST)
    errors: list[str] = []
    try:
        wait_dashboard_answers(proc, url + "/login", log)
        _queued_run(conn.ledger, tmp_path / "out")
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                page = browser.new_context().new_page()
                page.on("pageerror", lambda exc: errors.append(str(exc)))
                page.goto(f"{url}/runs/{RUN}")
                assert page.locator("#ledger-down").is_hidden()
                page.evaluate("window.__notReloaded = true")
                conn.close()
                srv.close()
                banner = page.locator("#ledger-down")
                banner.wait_for(state="visible", timeout=30_000)
                text = banner.inner_text()
                assert re.search(r"Ledger unreachable .*since \d\d:\d\d:\d\d", text), text
                assert "stale" in (page.locator("#live").get_attribute("class") or "")
                assert page.evaluate("window.__notReloaded") is True
            finally:
                browser.close()
    finally:
        proc.terminate()
        proc.wait(timeout=60)
        conn.close()
        srv.close()
    assert not errors, errors
