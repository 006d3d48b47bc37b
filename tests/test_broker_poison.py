"""A corrupt entry in a broker queue (not JSON, a JSON list, an envelope whose body is
not valid base64) is dropped, logged and counted, and the worker that popped it goes on
with the next message: real Redis, a real ``farm worker`` (Celery prefork), a real job.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from farm_testing import FAST, redis_and_worker, solo_job, solo_run, start_redis, wait_for
from farm_testing import submit as submit_run_on
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families

from farm.broker.celery_app import make_celery, publish_jobs
from farm.broker.connection import parse_redis_url
from farm.broker.queues import dropped_key, queue_key, stage_queue
from farm.operator.metrics import FarmCollector
from farm.sample import SampleInfo
from farm.scheduler.ledger import JobState, Ledger

pytestmark = [pytest.mark.redis]

METRIC = "farm_broker_messages_dropped_total"


def _bad_base64(queue: str) -> str:
    """A kombu envelope, complete but for its body: not base64."""
    return json.dumps(
        {
            "body": "!!!not-base64",
            "content-encoding": "utf-8",
            "content-type": "application/json",
            "headers": {},
            "properties": {
                "body_encoding": "base64",
                "delivery_info": {"exchange": "", "routing_key": queue},
                "delivery_mode": 2,
                "delivery_tag": "poisoned",
                "priority": 0,
            },
        }
    )


def _poison(r: object, queue: str) -> None:
    """One entry of each kind, on the queue's step-0 list, a priority list and a stage
    queue's list (a worker of every stage takes from all of them)."""
    render = stage_queue(queue, "render")
    r.lpush(queue_key(queue, 0), b"not json {\xff")  # type: ignore[attr-defined]
    r.lpush(queue_key(queue, 9), json.dumps([1, 2, 3]))  # type: ignore[attr-defined]
    r.lpush(queue_key(render, 0), _bad_base64(render))  # type: ignore[attr-defined]
    tagged = json.dumps({"__type__": "no-such-type", "__value__": 1})  # kombu refuses it
    r.lpush(queue_key(queue, 3), tagged)  # type: ignore[attr-defined]


def _dropped_metric(led: Ledger) -> dict[str, float]:
    registry = CollectorRegistry()
    registry.register(FarmCollector(lambda: led))
    text = generate_latest(registry).decode()
    return {
        s.labels["reason"]: s.value
        for f in text_string_to_metric_families(text)
        for s in f.samples
        if s.name == METRIC
    }


def test_a_consumer_drops_corrupt_entries_and_gets_the_next_message(tmp_path: Path) -> None:
    """kombu's polling get (``basic_get``) on the farm's transport: the three corrupt
    entries are dropped and counted, the real message behind them is delivered."""
    srv = start_redis(tmp_path / "redis")
    try:
        target = parse_redis_url(srv.url)
        app = make_celery(target, FAST)
        led = Ledger(target.client(), FAST)
        r = srv.client()
        r.lpush(FAST.queue, b"\x00\x01 not json")
        r.lpush(FAST.queue, json.dumps("a string"))
        r.lpush(FAST.queue, _bad_base64(FAST.queue))
        # JSON that kombu's own decoder refuses: an unknown type tag, a tagged datetime
        # that is no date, a tagged decimal that is no number, nesting past the stack.
        r.lpush(FAST.queue, json.dumps({"__type__": "no-such-type", "__value__": 1}))
        r.lpush(FAST.queue, json.dumps({"__type__": "datetime", "__value__": 5}))
        r.lpush(FAST.queue, json.dumps({"__type__": "decimal", "__value__": "x"}))
        r.lpush(FAST.queue, "[" * 100_000 + "]" * 100_000)
        assert publish_jobs(app, ["poison/train/seq_s0_f00000"], FAST.queue) == 1
        with app.connection_for_read() as conn:
            queue = conn.SimpleQueue(FAST.queue, no_ack=True)
            msg = queue.get(timeout=5)
            queue.close()
        assert msg.headers["id"].startswith("poison/train/seq_s0_f00000#"), msg.headers
        assert r.llen(FAST.queue) == 0
        assert led.broker_dropped() == {"not-json": 1, "not-an-envelope": 1,
                                        "bad-body-encoding": 1, "undecodable": 4}  # fmt: skip
        assert r.hgetall(dropped_key(FAST.key_prefix))
        assert _dropped_metric(led) == {"not-json": 1.0, "not-an-envelope": 1.0,
                                        "bad-body-encoding": 1.0, "undecodable": 4.0}  # fmt: skip
    finally:
        srv.close()


@pytest.mark.blender
def test_a_worker_drops_corrupt_queue_entries_and_runs_the_next_job(
    sample60: SampleInfo, tmp_path: Path
) -> None:
    def metric_starts_at_zero(srv: object, led: Ledger) -> None:
        assert _dropped_metric(led) == {"not-json": 0.0, "not-an-envelope": 0.0,
                                        "bad-body-encoding": 0.0, "undecodable": 0.0}  # fmt: skip

    with redis_and_worker(tmp_path, "poison-w", before_worker=metric_starts_at_zero) as (
        srv, led, w,
    ):  # fmt: skip
        celery_pid = led.worker_fields("poison-w")["celery_pid"]
        _poison(srv.client(), FAST.queue)
        wait_for(
            lambda: sum(led.broker_dropped().values()) == 4,
            60,
            f"the four corrupt entries to be dropped (log {w.log_path})",
        )
        assert w.proc.poll() is None, Path(w.log_path).read_text(errors="replace")[-3000:]
        submit_run_on(srv.url, solo_run("poison", sample60, tmp_path / "out", frame_limit=2))
        job = solo_job("poison")
        done = wait_for(
            lambda: (rec := led.job(job)) and rec.terminal and rec,
            300,
            f"the job (log {w.log_path})",
        )
        fields = led.worker_fields("poison-w")
        metric = _dropped_metric(led)
        alive = w.proc.poll() is None
    log = Path(w.log_path).read_text(errors="replace")
    assert alive, log[-3000:]
    assert done.state is JobState.SUCCEEDED, log[-3000:]  # type: ignore[attr-defined]
    assert fields["celery_pid"] == celery_pid, "Celery's main process was replaced"
    assert fields.get("consumer_restarts", "0") == "0", fields
    assert metric == {"not-json": 1.0, "not-an-envelope": 1.0, "bad-body-encoding": 1.0,
                      "undecodable": 1.0}  # fmt: skip
    for reason in ("not-json", "not-an-envelope", "bad-body-encoding", "undecodable"):
        assert "dropped a corrupt broker entry from queue blanketgen" in log
        assert f"({reason})" in log, reason
    assert "Unrecoverable error" not in log, log[-3000:]
