"""The Celery application: a carrier of "run job X" messages, nothing more.

The ledger decides whether X runs and who owns it; Celery only has to deliver the job
id to some worker, at least once. The settings follow what long GPU jobs on kombu's
Redis transport need (see the queue-reliability notes):

- JSON only, in and out (``accept_content``): pickle from a broker is code execution.
- ``task_acks_late`` with ``worker_prefetch_multiplier=1``: a worker holds one message
  at a time, acknowledged when the job is over, so a lost worker's message comes back.
- ``task_reject_on_worker_lost``: a killed pool child requeues its message (instead of
  acking it); the redelivery is capped by the ledger, not by Celery.
- a visibility timeout longer than any job (12 h by default): kombu never renews it,
  so a shorter one would hand a running job to a second worker. The ledger's lease
  guards against that anyway; this keeps it from happening in normal operation.
- no result backend: results live in the ledger.

``celery -A farm.broker.celery_app worker`` builds the app from ``FARM_REDIS_URL``;
the publishing side (``farm submit``, the reaper) builds one with :func:`make_celery`.
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Iterable
from dataclasses import dataclass

import redis
from celery import Celery

from farm.broker.connection import RedisTarget, parse_redis_url
from farm.settings import FarmSettings

#: The one task: its only argument is a job id.
TASK_NAME = "farm.run_job"
#: Task ids are ``<job id>#<random>``, so the broker's contents map back to jobs.
TASK_ID_SEP = "#"


def make_celery(target: RedisTarget, settings: FarmSettings) -> Celery:
    app = Celery("blanketgen", broker=target.broker_url, include=["farm.worker.tasks"])
    app.conf.update(
        broker_use_ssl=target.broker_use_ssl,
        broker_transport_options={
            "visibility_timeout": settings.visibility_timeout_s,
            "socket_timeout": 30,
            "socket_connect_timeout": 10,
            "health_check_interval": 15,
            "retry_on_timeout": True,
        },
        broker_connection_retry_on_startup=True,
        broker_connection_max_retries=None,  # ride out a Redis restart
        accept_content=["json"],
        task_serializer="json",
        result_serializer="json",
        event_serializer="json",
        result_accept_content=["json"],
        result_backend=None,
        task_ignore_result=True,
        task_store_errors_even_if_ignored=False,
        task_acks_late=True,
        task_acks_on_failure_or_timeout=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_default_queue=settings.queue,
        # A backstop only: the job's own timeout kills Blender well before this.
        task_time_limit=int(settings.job_timeout_s + 600),
        worker_max_tasks_per_child=200,
        worker_send_task_events=False,
        task_send_sent_event=False,
        worker_hijack_root_logger=False,
        worker_cancel_long_running_tasks_on_connection_loss=False,
        broker_heartbeat=0,
        enable_utc=True,
    )
    return app


def new_task_id(job_id: str) -> str:
    return f"{job_id}{TASK_ID_SEP}{uuid.uuid4().hex[:12]}"


def job_of_task(task_id: str) -> str:
    return task_id.split(TASK_ID_SEP, 1)[0]


def publish_jobs(app: Celery, job_ids: Iterable[str], queue: str) -> int:
    """Send one "run job X" message per id; returns how many were sent."""
    n = 0
    with app.producer_or_acquire() as producer:
        for job_id in job_ids:
            app.send_task(
                TASK_NAME,
                args=[job_id],
                task_id=new_task_id(job_id),
                queue=queue,
                producer=producer,
            )
            n += 1
    return n


@dataclass(frozen=True)
class JobPublisher:
    """Sends "run job X" for job ids on one queue: the one publish callable that the
    planner (submit), the worker (follow-up segments), the maintenance loop and the
    operator's re-queue are all handed, instead of a closure of their own each."""

    app: Celery
    queue: str

    def __call__(self, job_ids: Iterable[str]) -> int:
        return publish_jobs(self.app, job_ids, self.queue)


def broker_job_ids(r: redis.Redis, queue: str, *, chunk: int = 2000) -> set[str]:
    """Job ids with a message in the broker: waiting in the queue or delivered and not
    yet acknowledged (kombu's ``unacked`` hash)."""
    ids: set[str] = set()

    def _add(raw: str | bytes) -> None:
        try:
            msg = json.loads(raw)
        except (ValueError, TypeError):
            return
        if isinstance(msg, list):  # unacked entries are [message, exchange, routing key]
            msg = msg[0] if msg else {}
        task_id = (msg.get("headers") or {}).get("id") if isinstance(msg, dict) else None
        if task_id:
            ids.add(job_of_task(task_id))

    # kombu keeps one list per priority step: "<queue>" and "<queue>\x06\x16<n>".
    keys = [queue] + [k for k in r.scan_iter(match=f"{queue}\x06\x16*", count=1000)]
    for key in keys:
        start = 0
        while True:
            items = r.lrange(key, start, start + chunk - 1)
            for raw in items:
                _add(raw)
            if len(items) < chunk:
                break
            start += chunk
    for _, raw in r.hscan_iter("unacked", count=1000):
        _add(raw)
    return ids


def broker_message_count(r: redis.Redis, queue: str) -> int:
    """Messages waiting or in flight (a cheap upper bound used before a full scan)."""
    pipe = r.pipeline(transaction=False)
    pipe.llen(queue)
    pipe.hlen("unacked")
    return sum(pipe.execute())


def _app_from_env() -> Celery:
    settings = FarmSettings()
    url = settings.redis_url or os.environ.get("FARM_REDIS_URL")
    if not url:
        # Importable without a Redis URL (e.g. for `celery inspect`), but a worker
        # started this way fails at once with this message.
        url = "redis://farm-redis-url-not-set.invalid:6379/0"
    return make_celery(parse_redis_url(url), settings)


app = _app_from_env()
