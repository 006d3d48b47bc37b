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
- kombu's Redis transport with a parser that drops a corrupt queue entry (not JSON,
  not an envelope, a body its encoding cannot decode), logged and counted, instead of
  letting it stop the worker (:mod:`farm.broker.transport`).

``celery -A farm.broker.celery_app worker`` builds the app from ``FARM_REDIS_URL``;
the publishing side (``farm submit``, the reaper) builds one with :func:`make_celery`.
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import redis
from celery import Celery
from celery.utils.nodenames import anon_nodename
from celery.utils.saferepr import saferepr
from kombu.common import maybe_declare
from kombu.entity import maybe_delivery_mode
from kombu.serialization import dumps as kombu_dumps
from kombu.utils import json as kombu_json

from farm.broker.connection import RedisTarget, parse_redis_url
from farm.broker.queues import (
    PRIORITY_STEPS,
    STAGES,
    farm_queues,
    queue_key,
    queue_keys,
    stage_queue,
    worker_queues,
)
from farm.broker.transport import TRANSPORT
from farm.broker.transport import broker_url as farm_broker_url
from farm.settings import FarmSettings

#: The one task: its only argument is a job id.
TASK_NAME = "farm.run_job"
#: Task ids are ``<job id>#<random>``, so the broker's contents map back to jobs.
TASK_ID_SEP = "#"


#: Seconds past the job's own limits before Celery's hard time limit kills the task.
TIME_LIMIT_MARGIN_S = 600.0


def task_time_limit_s(settings: FarmSettings) -> float:
    """Celery's hard limit on one task: the longest a task may rightly take (Blender's
    timeout, then the wait for an unreachable ledger with a finished render, then the
    upload) and a margin."""
    return (
        settings.job_timeout_s
        + settings.record_patience_s
        + settings.s3_upload_timeout_s
        + TIME_LIMIT_MARGIN_S
    )


def make_celery(target: RedisTarget, settings: FarmSettings) -> Celery:
    broker = farm_broker_url(target.broker_url)
    app = Celery("blanketgen", broker=broker, include=["farm.worker.tasks"])
    app.conf.update(
        broker_use_ssl=target.broker_use_ssl,
        broker_transport_options={
            "visibility_timeout": settings.visibility_timeout_s,
            "socket_timeout": 30,
            "socket_connect_timeout": 10,
            "health_check_interval": 15,
            "retry_on_timeout": True,
            "farm_key_prefix": settings.key_prefix,  # the drop counter's (transport.py)
        },
        # kombu's Redis transport, which drops a corrupt queue entry instead of dying.
        broker_transport=TRANSPORT,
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
        # A backstop only: the job's own timeout kills Blender well before this, and a
        # finished render may then wait out a ledger outage (record_patience_s) and its
        # upload (upload_timeout_s) before the task returns: neither is to be cut short.
        task_time_limit=int(task_time_limit_s(settings)),
        worker_max_tasks_per_child=200,
        worker_send_task_events=False,
        # No remote control (pidbox): the farm never uses it (cancel and pause go through
        # the ledger), and without it a worker needs no Pub/Sub channel and no pidbox keys
        # in Redis, so the ACL users (docker/redis-acl.sh) grant none: nobody with a farm
        # password can broadcast `shutdown` to every worker.
        worker_enable_remote_control=False,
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


#: Messages per LPUSH (one pipeline round trip) when publishing many.
PUBLISH_BATCH = 500


def _origin(app: Celery) -> dict[str, Any]:
    """What ``send_task`` adds to every message from where it is sent (the same for all
    of one publish): the reply-to id of this thread, the node name, and, inside a
    worker's task (a follow-up), the parent and root task ids."""
    parent = app.current_worker_task
    root_id = parent_id = None
    if parent:
        root_id = parent.request.root_id or parent.request.id
        parent_id = parent.request.id
    levels = app.conf.task_repr_maxlevels
    return {
        "reply_to": app.thread_oid,
        "root_id": root_id,
        "parent_id": parent_id,
        "origin": anon_nodename(),
        "kwargsrepr": saferepr({}, app.amqp.kwargsrepr_maxsize, maxlevels=levels),
        "argsrepr_maxsize": app.amqp.argsrepr_maxsize,
        "maxlevels": levels,
        "serializer": app.conf.task_serializer,
        "sent_event": app.conf.task_send_sent_event,
    }


#: JSON text of a string, exactly as kombu's json writes it (ensure_ascii).
_json_str = json.encoder.encode_basestring_ascii  # type: ignore[attr-defined]


def _argsrepr(args: list[str], o: dict[str, Any]) -> str:
    """Celery's ``saferepr`` of the args, which is plain ``repr`` for a short printable
    id without quotes or backslashes (the farm's ids: 5 µs saved per message)."""
    (job_id,) = args
    if (
        len(job_id) < o["argsrepr_maxsize"] - 16
        and job_id.isprintable()
        and "'" not in job_id
        and "\\" not in job_id
    ):
        return repr(args)
    return saferepr(args, o["argsrepr_maxsize"], maxlevels=o["maxlevels"])


def _create_message(
    app: Celery, o: dict[str, Any], task_id: str, args: list[str], argsrepr: str
) -> tuple[dict[str, Any], dict[str, Any], Any]:
    """Celery's own task message for ``run job X`` with this publisher's origin fields
    (headers, properties, body): what ``send_task`` builds, for the batch publisher's
    template and for the full message it is checked against."""
    headers, properties, body, _ = app.amqp.create_task_message(
        task_id,
        TASK_NAME,
        args,
        None,
        reply_to=o["reply_to"],
        root_id=o["root_id"],
        parent_id=o["parent_id"],
        create_sent_event=o["sent_event"],
        ignore_result=None,
        origin=o["origin"],
        argsrepr=argsrepr,
        kwargsrepr=o["kwargsrepr"],
    )
    return headers, properties, body


def task_message(
    app: Celery,
    channel: Any,
    job_id: str,
    queue: str,
    *,
    delivery_mode: int = 2,
    origin: dict[str, Any] | None = None,
    task_id: str | None = None,
    delivery_tag: str | None = None,
    priority: int = 0,
) -> str:
    """The broker entry of one "run job X" message, as kombu's Redis transport stores it
    in the queue's list (a JSON envelope: headers, properties, base64 body).

    Built from the pieces Celery's ``send_task`` uses (the app's
    ``amqp.create_task_message`` with the arguments it passes, kombu's serializer
    registry, the channel's own ``prepare_message`` and body encoding), minus its
    per-message machinery: routing (a direct queue is kombu's anonymous exchange,
    routing key = queue), publish signals, connection checks, and the settings read
    again for every message (``origin``: read once per publish). Tests hold it equal to
    what ``send_task`` writes, field by field."""
    o = _origin(app) if origin is None else origin
    task_id = new_task_id(job_id) if task_id is None else task_id
    args = [job_id]
    headers, properties, body = _create_message(app, o, task_id, args, _argsrepr(args, o))
    content_type, content_encoding, payload = kombu_dumps(body, serializer=o["serializer"])
    properties = {**properties, "delivery_mode": delivery_mode}
    message = channel.prepare_message(
        payload, priority, content_type, content_encoding, headers, properties
    )
    message["body"], body_encoding = channel.encode_body(message["body"], channel.body_encoding)
    props = message["properties"]
    props["body_encoding"] = body_encoding
    props["delivery_tag"] = str(uuid.uuid4()) if delivery_tag is None else delivery_tag
    props["delivery_info"].update(exchange="", routing_key=queue)
    return kombu_json.dumps(message)


class TaskMessages:
    """Broker entries for many job ids of one publish, fast: :func:`task_message` run
    once on placeholders gives the entry's JSON text with a slot for each value that
    differs from job to job (task id, args repr, delivery tag, body); each job then
    fills the slots with its own JSON-encoded values. The template is checked against
    :func:`task_message` itself before it is used; if they differ (another Celery or
    kombu puts the job's values elsewhere) every entry is built the slow way."""

    _SLOTS = ("tid", "args", "tag", "body")

    def __init__(
        self, app: Celery, channel: Any, queue: str, *, delivery_mode: int = 2, priority: int = 0
    ):
        self.app, self.channel, self.queue, self.mode = app, channel, queue, delivery_mode
        self.priority = priority
        self.origin = _origin(app)
        self.encoding = channel.body_encoding
        self.template: str | None = None
        try:
            self.template, self.body_head, self.body_tail = self._template()
            probe = "probe/train/seq_s0_f00048"
            tid, tag = new_task_id(probe), str(uuid.uuid4())
            ok = json.loads(self._fast(probe, tid, tag)) == json.loads(self._slow(probe, tid, tag))
        except (ValueError, TypeError, KeyError):
            ok = False
        if not ok:
            self.template = None

    def _slow(self, job_id: str, tid: str | None = None, tag: str | None = None) -> str:
        return task_message(
            self.app,
            self.channel,
            job_id,
            self.queue,
            delivery_mode=self.mode,
            origin=self.origin,
            task_id=tid,
            delivery_tag=tag,
            priority=self.priority,
        )

    def _template(self) -> tuple[str, str, str]:
        tok = {name: f"\x00{name}\x00" for name in (*self._SLOTS, "job")}
        o = {**self.origin}
        headers, properties, body = _create_message(
            self.app, o, tok["tid"], [tok["job"]], tok["args"]
        )
        content_type, content_encoding, payload = kombu_dumps(body, serializer=o["serializer"])
        job_json = kombu_json.dumps(tok["job"])
        if payload.count(job_json) != 1:
            raise ValueError("the job id is not where the template expects it")
        head, tail = payload.split(job_json)
        message = self.channel.prepare_message(
            tok["body"], self.priority, content_type, content_encoding, headers,
            {**properties, "delivery_mode": self.mode},
        )  # fmt: skip
        props = message["properties"]
        props["body_encoding"] = self.channel.encode_body(payload, self.encoding)[1]
        props["delivery_tag"] = tok["tag"]
        props["delivery_info"].update(exchange="", routing_key=self.queue)
        text = kombu_json.dumps(message).replace("%", "%%")
        for name in self._SLOTS:
            text = text.replace(kombu_json.dumps(tok[name]), f"%({name})s")
        if "\\u0000" in text:  # a placeholder left over (a value derived from one)
            raise ValueError("a placeholder was copied into another field")
        return text, head, tail

    def _fast(self, job_id: str, tid: str, tag: str) -> str:
        assert self.template is not None
        body = self.body_head + _json_str(job_id) + self.body_tail
        return self.template % {
            "tid": _json_str(tid),
            "args": _json_str(_argsrepr([job_id], self.origin)),
            "tag": _json_str(tag),
            "body": _json_str(self.channel.encode_body(body, self.encoding)[0]),
        }

    def __call__(self, job_id: str) -> str:
        if self.template is None:
            return self._slow(job_id)
        return self._fast(job_id, new_task_id(job_id), str(uuid.uuid4()))


#: For each job id of a publish, the queue its message goes to.
Routes = Callable[[list[str]], list[str]]


#: For each job id of a publish, the message priority it goes with.
Priorities = Callable[[list[str]], list[int]]


def publish_jobs(
    app: Celery,
    job_ids: Iterable[str],
    queue: str,
    *,
    batch: int = PUBLISH_BATCH,
    priorities: Priorities | None = None,
    routes: Routes | None = None,
) -> int:
    """Send one "run job X" message per id; returns how many were sent.

    Batched: each ``batch`` messages of one priority go to its list in one LPUSH (one
    round trip, all or none of them), in order (the first id is consumed first),
    instead of one ``send_task`` per job (:class:`TaskMessages` builds the entries).
    ``priorities`` gives each id its message priority (its run's, see
    :mod:`farm.scheduler.priority`); without it every message is priority 0.
    ``routes`` gives each id its queue (:func:`stage_queue`); without it, ``queue``. The
    connection is the app's broker connection (its URL, TLS and password). A batch
    that fails on a lost connection is sent once more after reconnecting: a duplicate
    is harmless (a worker drops a message for a job that is not queued, or owned), a
    missing message is what reconciliation repairs.
    """
    ids = list(job_ids)
    if not ids:
        return 0
    levels = priorities(ids) if priorities is not None else [0] * len(ids)
    targets = routes(ids) if routes is not None else [queue] * len(ids)
    groups: dict[tuple[str, int], list[str]] = {}
    for job_id, target, level in zip(ids, targets, levels, strict=True):
        groups.setdefault((target, level), []).append(job_id)
    sent = 0
    with app.connection_for_write() as conn:
        channel = conn.default_channel
        for (target, level), group in groups.items():
            q = app.amqp.queues[target]
            maybe_declare(q, channel)
            mode = maybe_delivery_mode(
                q.exchange.delivery_mode or app.conf.task_default_delivery_mode
            )
            message = TaskMessages(app, channel, target, delivery_mode=mode, priority=level)
            key = queue_key(target, level)
            for i in range(0, len(group), batch):
                entries = [message(job_id) for job_id in group[i : i + batch]]
                for attempt in range(2):
                    try:
                        with channel.conn_or_acquire() as client:
                            client.lpush(key, *entries)
                        break
                    except (redis.ConnectionError, redis.TimeoutError):
                        if attempt:
                            raise
                sent += len(entries)
    return sent


#: Move one waiting message to another list, if it is still waiting (a worker may
#: have taken it meanwhile: then nothing is pushed, so nothing is delivered twice).
_MOVE_MESSAGE = """
if redis.call('LREM', KEYS[1], 1, ARGV[1]) == 1 then
  redis.call('LPUSH', KEYS[2], ARGV[2])
  return 1
end
return 0
"""


def reprioritise(app: Celery, queue: str, job_prefix: str, priority: int) -> int:
    """Give the waiting messages of the jobs whose ids start with ``job_prefix`` (a
    run's ``<run>/``) ``priority``: each is moved to that priority's list with the
    priority in its properties (where kombu files it again if it is ever restored),
    oldest first so that they keep their order. Returns how many moved.

    Messages delivered and not yet acknowledged are running jobs; they keep theirs."""
    moved = 0
    with app.connection_for_write() as conn, conn.default_channel.conn_or_acquire() as client:
        move = client.register_script(_MOVE_MESSAGE)
        pairs = [(key, queue_key(q, priority)) for q in farm_queues(queue) for key in queue_keys(q)]
        for key, target in pairs:
            if key == target:
                continue
            for raw in reversed(client.lrange(key, 0, -1)):
                try:
                    msg = json.loads(raw)
                    task_id = msg["headers"]["id"]
                except (ValueError, TypeError, KeyError):
                    continue
                if not job_of_task(task_id).startswith(job_prefix):
                    continue
                msg["properties"]["priority"] = priority
                moved += int(move(keys=[key, target], args=[raw, kombu_json.dumps(msg)]))
    return moved


def publish_jobs_one_by_one(app: Celery, job_ids: Iterable[str], queue: str) -> int:
    """One ``send_task`` per id, the way the farm published before batching (kept for
    the benches' before/after and the tests that hold both formats equal)."""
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
    #: Each job's message priority (its run's); None: all priority 0.
    priorities: Priorities | None = None
    #: Each job's queue (its stage's); None: all on ``queue``.
    routes: Routes | None = None

    def __call__(self, job_ids: Iterable[str]) -> int:
        return publish_jobs(
            self.app, job_ids, self.queue, priorities=self.priorities, routes=self.routes
        )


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

    for key in (k for q in farm_queues(queue) for k in queue_keys(q)):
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


def broker_message_count(r: redis.Redis, queue: str, *, only: list[str] | None = None) -> int:
    """Messages waiting or in flight, in every queue of the farm (``only``: in those
    queues, and in flight anywhere): a cheap upper bound used before a full scan."""
    pipe = r.pipeline(transaction=False)
    for key in (k for q in (only or farm_queues(queue)) for k in queue_keys(q)):
        pipe.llen(key)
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


__all__ = [
    "PRIORITY_STEPS",
    "STAGES",
    "JobPublisher",
    "broker_job_ids",
    "broker_message_count",
    "farm_queues",
    "make_celery",
    "publish_jobs",
    "queue_key",
    "queue_keys",
    "reprioritise",
    "stage_queue",
    "worker_queues",
]
