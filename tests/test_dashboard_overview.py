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
    with TestClient(create_app(dash)) as client:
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
