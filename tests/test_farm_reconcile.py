"""Reaper and reconciliation against a real Redis with real Celery (kombu) messages."""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from farm_testing import start_redis

from farm.broker.celery_app import broker_job_ids, broker_message_count, make_celery, publish_jobs
from farm.broker.connection import parse_redis_url
from farm.broker.embedded_redis import EmbeddedRedis
from farm.scheduler.ledger import JobState, Ledger
from farm.scheduler.maintenance import Maintenance
from farm.scheduler.plan import RunSettings, make_job
from farm.settings import FarmSettings

pytestmark = pytest.mark.redis

SETTINGS = FarmSettings(lease_s=0.3, reconcile_grace_s=0.0, reaper_interval_s=0.01)
RUN = RunSettings(name="rc", dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=Path("/o"))


@pytest.fixture()
def env(tmp_path: Path) -> Iterator[tuple[EmbeddedRedis, Ledger, Maintenance, list[str]]]:
    srv = start_redis(tmp_path / "redis")
    led = Ledger(srv.client(), SETTINGS)
    app = make_celery(parse_redis_url(srv.url), SETTINGS)
    published: list[str] = []

    def publish(ids: list[str]) -> None:
        published.extend(ids)
        publish_jobs(app, ids, SETTINGS.queue)

    led.create_run(RUN)
    yield srv, led, Maintenance(led, publish, SETTINGS), published
    srv.close()


def _jobs(n: int) -> list:
    return [make_job(RUN, "train", "seq", 0, 100 * i, 100 * i + 100, 10_000) for i in range(n)]


def test_queued_jobs_missing_from_the_broker_are_republished(env: tuple) -> None:
    srv, led, maint, published = env
    jobs = _jobs(5)
    ids = led.add_jobs(jobs, enqueue=True)
    maint.publish(ids[:3])  # the publisher "died" before sending the last two
    published.clear()
    assert broker_job_ids(led.r, SETTINGS.queue) == set(ids[:3])
    assert maint.reconcile(force=True) == ids[3:]
    assert broker_job_ids(led.r, SETTINGS.queue) == set(ids)
    assert maint.reconcile(force=True) == []  # nothing missing any more
    # Without force, agreeing counts skip the scan.
    assert maint.reconcile() == [] and broker_message_count(led.r, SETTINGS.queue) == 5


def test_lost_messages_are_noticed_by_the_cheap_check(env: tuple) -> None:
    srv, led, maint, published = env
    ids = led.add_jobs(_jobs(4), enqueue=True)
    maint.publish(ids)
    led.r.delete(SETTINGS.queue)  # the broker's list is gone (e.g. lost in a crash)
    assert broker_message_count(led.r, SETTINGS.queue) == 0
    assert sorted(maint.reconcile()) == sorted(ids)


def test_young_queued_jobs_are_left_to_their_publisher(env: tuple) -> None:
    srv, led, _, published = env
    maint = Maintenance(
        led, published.extend, SETTINGS.model_copy(update={"reconcile_grace_s": 60})
    )
    led.add_jobs(_jobs(2), enqueue=True)
    assert maint.reconcile(force=True) == []


def test_only_one_reconciler_at_a_time(env: tuple) -> None:
    srv, led, maint, _ = env
    ids = led.add_jobs(_jobs(2), enqueue=True)
    led.r.set(f"{led.p}:lock:reconcile", "someone-else", ex=30)
    assert maint.reconcile(force=True) == []
    led.r.delete(f"{led.p}:lock:reconcile")
    assert sorted(maint.reconcile(force=True)) == sorted(ids)


def test_reaped_jobs_are_published_again(env: tuple) -> None:
    srv, led, maint, published = env
    (job,) = _jobs(1)
    led.add_jobs([job], enqueue=True)
    assert led.claim(job.job_id, "gone", uuid.uuid4().hex).ok
    time.sleep(0.4)
    assert maint.reap() == [job.job_id]
    assert published == [job.job_id]
    assert led.state(job.job_id) is JobState.QUEUED
    assert job.job_id in broker_job_ids(led.r, SETTINGS.queue)


def test_a_restarted_redis_triggers_a_full_reconcile(env: tuple) -> None:
    srv, led, maint, published = env
    ids = led.add_jobs(_jobs(3), enqueue=True)
    maint.publish(ids)
    maint.start()
    published.clear()
    # The messages are lost but an unrelated stale message keeps the counts equal, so
    # only a full reconcile (forced by the restart) finds them.
    led.r.delete(SETTINGS.queue)
    for _ in range(3):
        led.r.lpush(SETTINGS.queue, '{"headers": {"id": "rc/train/other#1"}}')
    srv.stop()
    srv.start()
    maint.tick()
    assert sorted(published) == sorted(ids)
