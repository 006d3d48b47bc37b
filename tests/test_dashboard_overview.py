"""The overview page says when nobody is working, and shows the run's settings.

The real dashboard app (Starlette's TestClient) over a real redis-server, with a run
whose jobs are queued: first with a live worker registered, then with none.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from farm_testing import FAST
from fastapi.testclient import TestClient

from farm.broker.embedded_redis import EmbeddedRedis
from farm.contract import ClothSettings, SceneSettings
from farm.dashboard.app import Dashboard, create_app
from farm.scheduler.connection import connect
from farm.scheduler.ledger import Ledger
from farm.scheduler.plan import RunSettings, make_job

pytestmark = pytest.mark.redis


@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[Ledger, TestClient]]:
    srv = EmbeddedRedis(tmp_path / "redis").start()
    conn = connect(srv.url, settings=FAST)
    dash = Dashboard(conn=conn, token="t" * 32)
    with TestClient(create_app(dash), base_url="http://localhost") as client:
        yield conn.ledger, client
    conn.close()
    srv.close()


def test_the_overview_warns_when_queued_jobs_have_no_worker(
    served: tuple[Ledger, TestClient], tmp_path: Path
) -> None:
    led, client = served
    scene = SceneSettings(cloth=ClothSettings(grid=23))
    run = RunSettings(
        name="idle", dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=tmp_path / "o",
        scene=scene,
    )  # fmt: skip
    led.create_run(run)
    led.add_jobs([make_job(run, "train", "seqA", 0, 0, 40, 40)], enqueue=True)
    led.register_worker("w1", {"host": "h"})
    page = client.get("/runs/idle").text
    assert 'id="nobody-working"' not in page
    # The effective settings, as a --config file would give them.
    settings = re.search(r'data-table="cloth">(.*?)</table>', page, re.S)
    assert settings and re.search(r"<th>grid</th><td>23</td>", settings.group(1))
    led.unregister_worker("w1")
    page = client.get("/runs/idle").text
    banner = re.search(r'id="nobody-working"[^>]*>(.*?)</section>', page, re.S)
    assert banner and "No live worker" in banner.group(1) and "1 queued" in banner.group(1)
    assert 'data-count="eta">no live worker<' in page
    fragment = client.get("/runs/idle/partial/overview").text
    assert 'id="nobody-working"' in fragment
    assert client.get("/api/runs/idle/overview").json()["nobody_working"] is True


def _small_run(led: Ledger, tmp_path: Path, name: str, n: int) -> list[str]:
    run = RunSettings(
        name=name, dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=tmp_path / name
    )
    led.create_run(run)
    jobs = [make_job(run, "train", f"seq{i}", 0, 0, 10, 10) for i in range(n)]
    led.add_jobs(jobs, enqueue=True)
    return [j.job_id for j in jobs]


def test_every_live_region_answers_304_until_its_content_changes(
    served: tuple[Ledger, TestClient], tmp_path: Path
) -> None:
    led, client = served
    ids = _small_run(led, tmp_path, "lv", 3)
    led.register_worker("w1", {"host": "h", "device": "cpu"})
    pages = {
        "/runs/lv": "/runs/lv/partial/overview",
        "/runs/lv/jobs?state=queued": "/runs/lv/partial/jobs?state=queued&page_no=1",
        "/runs/lv/review?show=all": "/runs/lv/partial/review?show=all&page_no=1",
        "/workers?run=lv": "/partial/workers?run=lv",
        f"/job/{ids[0]}": f"/job-partial/{ids[0]}",
    }
    for page_url, fragment_url in pages.items():
        html = client.get(page_url).text
        # The page names its fragment: one mechanism (data-poll) on every live page.
        assert f'data-poll="{fragment_url.replace("&", "&amp;")}"' in html, page_url
    etags = {}
    for url in pages.values():
        first = client.get(url)
        assert first.status_code == 200 and first.headers["etag"], url
        again = client.get(url, headers={"If-None-Match": first.headers["etag"]})
        # The overview and the workers page show ages that move with the clock.
        if url.startswith(("/runs/lv/partial/jobs", "/runs/lv/partial/review")):
            assert again.status_code == 304 and again.content == b"", url
        etags[url] = first.headers["etag"]
    # A job starts: the jobs fragment (filtered on queued) and the review page change.
    assert led.claim(ids[0], "w1", "tok").ok
    jobs = client.get(
        "/runs/lv/partial/jobs?state=queued&page_no=1",
        headers={"If-None-Match": etags["/runs/lv/partial/jobs?state=queued&page_no=1"]},
    )
    assert jobs.status_code == 200 and ids[0] not in jobs.text and ids[1] in jobs.text
    assert '<b id="matched">2</b>' in jobs.text
    review = client.get(
        "/runs/lv/partial/review?show=all&page_no=1",
        headers={"If-None-Match": etags["/runs/lv/partial/review?show=all&page_no=1"]},
    )
    assert review.status_code == 200
    # The view counts outside the polled region come along, marked to be swapped in.
    views = re.search(
        r'<nav class="views" id="review-views" data-oob>(.*?)</nav>', review.text, re.S
    )
    assert views and re.search(r'data-view="running">1<', views.group(1))
    workers = client.get("/partial/workers?run=lv").text
    assert 'data-worker="w1"' in workers


def test_pause_resume_priority_and_cancel_from_the_dashboard(
    served: tuple[Ledger, TestClient], tmp_path: Path
) -> None:
    led, client = served
    ids = _small_run(led, tmp_path, "ctl", 3)
    hdr = {"X-Farm-Token": "t" * 32}
    # Without the token nothing changes.
    assert client.post("/api/pause", json={"run": "ctl"}).status_code == 403
    assert client.post("/api/cancel", json={"jobs": ids[:1]}).status_code == 403
    assert led.run_paused("ctl") is None
    r = client.post("/api/pause", json={"run": "ctl", "who": "gil"}, headers=hdr)
    assert r.status_code == 200 and r.json()["by"] == "gil"
    assert led.run_paused("ctl")[0] == "gil"  # type: ignore[index]
    assert client.post("/api/pause", json={"run": "nope"}, headers=hdr).status_code == 404
    client.cookies.set("farm_dashboard_token", "t" * 32)
    page = client.get("/runs/ctl").text
    assert 'data-run-action="resume"' in page and 'id="run-paused"' in page
    r = client.post("/api/resume", json={"run": "ctl", "who": "gil"}, headers=hdr)
    assert r.status_code == 200 and r.json()["published"] == 3
    again = client.post("/api/resume", json={"run": "ctl"}, headers=hdr)
    assert again.status_code == 409 and "not paused" in again.json()["error"]
    assert 'data-run-action="pause"' in client.get("/runs/ctl").text
    r = client.post("/api/priority", json={"run": "ctl", "priority": "high"}, headers=hdr)
    assert r.status_code == 200 and r.json()["previous"] == "normal" and r.json()["moved"] == 3
    assert led.run_priority("ctl").value == "high"
    assert client.get("/api/runs/ctl/overview").json()["priority"] == "high"
    bad = client.post("/api/priority", json={"run": "ctl", "priority": "asap"}, headers=hdr)
    assert bad.status_code == 422
    assert led.claim(ids[0], "w1", "tok").ok
    r = client.post("/api/cancel", json={"jobs": [ids[0], ids[1]], "who": "gil"}, headers=hdr)
    assert r.status_code == 200
    assert r.json()["cancelled"] == {ids[0]: "running", ids[1]: "queued"}
    rec = led.job(ids[0])
    assert rec is not None and rec.state.value == "failed" and rec.failure_class == "cancelled"
    assert "gil" in rec.message
    # A job that is over cannot be cancelled: the refusal names it.
    r = client.post("/api/cancel", json={"jobs": [ids[0]]}, headers=hdr)
    assert r.status_code == 409 and ids[0] in r.json()["error"]
    assert 'data-action="cancel" disabled' in client.get(f"/job/{ids[0]}").text
