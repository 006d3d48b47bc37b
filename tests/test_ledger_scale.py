"""The ledger at scale, against a real redis-server: its counters equal a full scan
of the jobs after any mix of transitions, batched publishing writes what Celery's
``send_task`` writes and a real Celery worker consumes each message exactly once, and a
re-submission publishes nothing.
"""

from __future__ import annotations

import base64
import json
import random
import time
import uuid
from collections import Counter, defaultdict
from pathlib import Path

import pytest
import redis
from farm_testing import start_redis, start_worker, stop_workers, wait_for

from farm.broker.celery_app import (
    TASK_NAME,
    JobPublisher,
    TaskMessages,
    broker_job_ids,
    job_of_task,
    make_celery,
    publish_jobs,
    publish_jobs_one_by_one,
    task_message,
)
from farm.broker.connection import parse_redis_url
from farm.broker.embedded_redis import EmbeddedRedis
from farm.contract import FailureClass
from farm.operator.tracker import RunTracker
from farm.operator.views import overview, overview_by_scan
from farm.scheduler.ledger import JobState, Ledger, RunStats
from farm.scheduler.maintenance import Maintenance
from farm.scheduler.plan import RunSettings, make_job
from farm.scheduler.submit import submit_run
from farm.settings import FarmSettings

pytestmark = pytest.mark.redis

RUN = RunSettings(name="sc", dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=Path("/o"))
GROUPS = (("train", "seqA"), ("train", "seqB"), ("validation", "seqC"), ("test", "seqD"))
REASONS = ("gt_error", "cloth_failure", "other")


# -- the reference: every job's hash ------------------------------------------------------


def scan(led: Ledger, run: str, since: float) -> dict:
    """What the counters must say, from every job's hash (the rules of farm status:
    a succeeded video counts its frames done, a job to run its frames expected, a
    running one at least its frames done, failed and excluded jobs nothing)."""
    ids = list(led.iter_jobs(run))
    entered = dict(led.r.zrange(f"bg:run:{run}:st:succeeded", 0, -1, withscores=True))
    groups: dict[str, dict] = defaultdict(lambda: {"jobs": Counter(), "fd": 0, "fe": 0, "gt": 0})
    out = {"fd": 0, "fe": 0, "failed": Counter(), "excluded": Counter(), "tp_jobs": 0}
    out["tp_frames"] = 0
    for rec in led.jobs(ids):
        g = groups[f"{rec.split}/{rec.sequence}"]
        g["jobs"][rec.state.value] += 1
        fd, fe = rec.frames_done, rec.frames_expected or 0
        if rec.state is JobState.SUCCEEDED:
            done, expected = fd, fd
            g["gt"] += rec.gt_suspect
            if entered[rec.id] >= round(since * 1000):
                out["tp_jobs"] += 1
                out["tp_frames"] += fd
        elif rec.state is JobState.RUNNING:
            done, expected = fd, max(fe, fd)
        elif rec.state in (JobState.PLANNED, JobState.QUEUED):
            done, expected = 0, fe
        else:
            done = expected = 0
            if rec.state is JobState.FAILED:
                out["failed"][rec.failure_class or "unknown"] += 1
            else:
                out["excluded"][rec.exclude_reason or "unknown"] += 1
        g["fd"] += done
        g["fe"] += expected
        out["fd"] += done
        out["fe"] += expected
    out["groups"] = {
        k: (dict(v["jobs"]), v["fd"], v["fe"], v["gt"]) for k, v in sorted(groups.items())
    }
    out["by_state"] = {s.value: 0 for s in JobState}
    for v in groups.values():
        for st, n in v["jobs"].items():
            out["by_state"][st] += n
    out["total"] = len(ids)
    out["gt_suspect"] = led.r.zcard(f"bg:run:{run}:gt_suspect")
    out["failed"], out["excluded"] = dict(out["failed"]), dict(out["excluded"])
    return out


def counted(st: RunStats) -> dict:
    return {
        "fd": st.frames_done,
        "fe": st.frames_expected,
        "failed": st.failed_by_class,
        "excluded": st.excluded_by_reason,
        "tp_jobs": st.succeeded_since,
        "tp_frames": st.frames_since,
        "groups": {
            k: (g.jobs, g.frames_done, g.frames_expected, g.gt_suspect)
            for k, g in sorted(st.groups.items())
        },
        "by_state": st.by_state,
        "total": st.total,
        "gt_suspect": st.gt_suspect,
    }


def assert_counters_match(led: Ledger, run: str = RUN.name, window_s: float = 900.0) -> None:
    st = led.run_stats(run, window_s=window_s)
    assert counted(st) == scan(led, run, st.since)


def _comparable(ov: dict) -> dict:
    """An overview without what depends on the moment it was read."""
    ov = {k: v for k, v in ov.items() if k not in ("at", "eta_s", "workers")}
    ov["throughput"] = {k: ov["throughput"][k] for k in ("jobs", "frames")}
    return ov


# -- a random walk through every transition ------------------------------------------------


class Walk:
    """Random transitions of one run through the ledger's real scripts."""

    def __init__(self, r: redis.Redis, seed: int):
        self.rng = random.Random(seed)
        base = {"attempt_cap": 3, "lost_cap": 3, "reaper_interval_s": 0.01}
        self.led = Ledger(r, FarmSettings(lease_s=30.0, **base))  # type: ignore[arg-type]
        # Leases that run out at once: for the reaper and the takeover by a new claim.
        self.brief = Ledger(r, FarmSettings(lease_s=0.001, **base))  # type: ignore[arg-type]
        self.led.create_run(RUN)
        self.tokens: dict[str, str] = {}
        self.next_start: dict[tuple[str, str, int], int] = defaultdict(int)

    def jobs(self, n: int) -> list:
        out = []
        for _ in range(n):
            split, seq = self.rng.choice(GROUPS)
            subject = self.rng.randrange(2)
            start = self.next_start[(split, seq, subject)]
            self.next_start[(split, seq, subject)] = start + 48
            end = start + self.rng.choice((20, 48))
            out.append(make_job(RUN, split, seq, subject, start, end, 10_000))
        return out

    def ids(self, state: JobState) -> list[str]:
        return [i for i, _ in self.led.state_members(RUN.name, state)]

    def pick(self, state: JobState) -> str | None:
        ids = self.ids(state)
        return self.rng.choice(ids) if ids else None

    def running(self) -> tuple[str, str] | None:
        live = [(i, t) for i, t in self.tokens.items() if self.led.state(i) is JobState.RUNNING]
        return self.rng.choice(live) if live else None

    def step(self) -> str:
        led, rng = self.led, self.rng
        op = rng.choice(
            (
                "add", "enqueue", "claim", "claim", "claim", "claim", "heartbeat", "heartbeat",
                "complete", "complete", "complete", "fail", "fail", "release", "reap", "steal",
                "exclude", "include", "requeue", "due", "heartbeat_stale",
            )
        )  # fmt: skip
        if op == "add":
            led.add_jobs(self.jobs(rng.randint(1, 4)), enqueue=rng.random() < 0.7)
        elif op == "enqueue" and (ids := self.ids(JobState.PLANNED)):
            led.enqueue(rng.sample(ids, min(3, len(ids))))
        elif op == "claim" and (job := self.pick(JobState.QUEUED)):
            tok = uuid.uuid4().hex
            who = self.brief if rng.random() < 0.2 else led
            if who.claim(job, "w", tok).ok:
                self.tokens[job] = tok
        elif op in ("heartbeat", "heartbeat_stale") and (run := self.running()):
            job, tok = run
            if op == "heartbeat_stale":
                tok = "stale"
            done = rng.randint(0, 70)
            expected = rng.choice((None, rng.randint(10, 60)))
            led.heartbeat(job, tok, frames_done=done, frames_expected=expected)
        elif op == "complete" and (run := self.running()):
            job, tok = run
            fields: dict = {"frames_done": rng.randint(0, 60), "stop_reason": "frame_limit"}
            if rng.random() < 0.6:
                fields["gt_suspect"] = rng.choice((True, False))
            rec = led.job(job)
            follow = None
            if rec and rng.random() < 0.4:
                start = rec.start_frame + 7
                follow = make_job(
                    RUN, rec.split, rec.sequence, rec.subject, start, start + 40, 10_000,
                    previous=job,
                )  # fmt: skip
            led.complete(job, tok, fields, follow_up=follow)
        elif op == "fail" and (run := self.running()):
            job, tok = run
            cls = rng.choice(
                (FailureClass.SIMULATION, FailureClass.RENDER, FailureClass.BAD_INPUT,
                 FailureClass.LOST_WORKER, FailureClass.STORAGE)
            )  # fmt: skip
            led.fail(
                job, tok, cls, "boom", final=rng.random() < 0.2,
                fields={"frames_done": rng.randint(0, 10)},
                backoff_s=rng.choice((0.0, 0.0, 0.05)),
            )  # fmt: skip
        elif op == "release" and (run := self.running()):
            led.release(*run, "shutting down")
        elif op == "reap":
            time.sleep(0.003)
            self.brief.reap()
        elif op == "steal" and (job := self.pick(JobState.RUNNING)):
            time.sleep(0.003)
            tok = uuid.uuid4().hex
            if led.claim(job, "thief", tok).ok:  # only an expired lease is taken over
                self.tokens[job] = tok
        elif op == "exclude":
            states = (JobState.SUCCEEDED, JobState.FAILED, JobState.EXCLUDED, JobState.RUNNING,
                      JobState.QUEUED, JobState.PLANNED)  # fmt: skip
            if job := self.pick(rng.choice(states)):
                led.exclude(job, rng.choice(REASONS), who="t")
        elif op == "include" and (job := self.pick(JobState.EXCLUDED)):
            led.include(job, who="t")
        elif op == "requeue":
            ids = self.ids(JobState.FAILED) + self.ids(JobState.EXCLUDED)
            if ids:
                led.requeue(rng.sample(ids, min(2, len(ids))), reset=rng.random() < 0.5)
        elif op == "due":
            time.sleep(0.02)
            led.due_retries()
        return op


def test_counters_equal_a_full_scan_after_random_transitions(r: redis.Redis) -> None:
    walk = Walk(r, seed=14)
    walk.led.add_jobs(walk.jobs(30), enqueue=True)
    walk.led.add_jobs(walk.jobs(5))
    assert_counters_match(walk.led)
    ops: Counter[str] = Counter()
    reached: set[str] = set()
    for n in range(1, 701):
        ops[walk.step()] += 1
        reached |= {s for s, k in walk.led.counts(RUN.name).items() if k}
        if n % 50 == 0:
            assert_counters_match(walk.led)
    # Every kind of transition was taken, and every state reached.
    assert set(ops) >= {"claim", "complete", "fail", "reap", "steal", "exclude", "requeue"}
    assert reached == {s.value for s in JobState}
    # End with some of everything, then compare whole overviews.
    led = walk.led
    for job in walk.ids(JobState.QUEUED)[:6]:
        tok = uuid.uuid4().hex
        if led.claim(job, "w", tok).ok:
            led.fail(job, tok, FailureClass.RENDER, "render failed", final=True)
    for job in walk.ids(JobState.SUCCEEDED)[:2] + walk.ids(JobState.QUEUED)[:2]:
        led.exclude(job, "gt_error", who="t")
    st = led.run_stats(RUN.name)
    assert st.failed_by_class and st.excluded_by_reason and st.gt_suspect
    assert_counters_match(led)
    # The overview from the counters is the overview from every job's row.
    tracker = RunTracker(walk.led, RUN.name)
    fast = overview(tracker, failures=20).model_dump(mode="json")
    slow = overview_by_scan(RunTracker(walk.led, RUN.name), failures=20).model_dump(mode="json")
    assert _comparable(fast) == _comparable(slow)
    assert fast["recent_failures"] and fast["throughput"]["jobs"] > 0
    # The failure stream holds what a scan back through the history finds.
    scanned = led.recent_events(RUN.name, count=30, types=("failed", "retry", "lost"), scan=50_000)
    kept = led.recent_failures(RUN.name, 30)
    assert kept is not None and [(e.id, e.fields) for e in kept] == [
        (e.id, e.fields) for e in scanned
    ]


def test_throughput_windows_count_exactly_to_the_millisecond(r: redis.Redis) -> None:
    led = Ledger(r, FarmSettings(lease_s=30.0))
    led.create_run(RUN)
    ids = led.add_jobs([make_job(RUN, "train", "seqA", 0, 48 * i, 48 * i + 40, 10_000)
                        for i in range(24)], enqueue=True)  # fmt: skip
    for k, job in enumerate(ids):
        tok = uuid.uuid4().hex
        assert led.claim(job, "w", tok).ok
        assert led.complete(job, tok, {"frames_done": 1 + k})[0]
        time.sleep(0.11)  # spread over ~2.6 s: windows start inside a second's bucket
    for window in (0.05, 0.3, 0.75, 1.0, 1.4, 2.2, 900.0):
        assert_counters_match(led, window_s=window)
    st = led.run_stats(RUN.name, window_s=1.0)
    assert 0 < st.succeeded_since < 24
    # A job that leaves 'succeeded' leaves the window too; coming back counts anew.
    led.exclude(ids[-1], "other", who="t")
    assert_counters_match(led, window_s=1.0)
    assert led.include(ids[-1], who="t") == "succeeded"
    assert_counters_match(led, window_s=0.2)
    assert led.run_stats(RUN.name, window_s=0.2).succeeded_since == 1


# -- batched publishing --------------------------------------------------------------------


def _entries(r: redis.Redis, queue: str) -> list[dict]:
    return [json.loads(x) for x in reversed(r.lrange(queue, 0, -1))]  # oldest first


def _normalized(entry: dict) -> dict:
    """A queue entry with its random parts (task id, delivery tag) masked."""
    e = json.loads(json.dumps(entry))
    tid = e["headers"]["id"]
    for part in (e["headers"], e["properties"]):
        for k, v in part.items():
            if v == tid:
                part[k] = "<task id>"
    e["properties"]["delivery_tag"] = "<tag>"
    return e


def test_batched_messages_are_what_send_task_writes(server: EmbeddedRedis, r: redis.Redis) -> None:
    settings = FarmSettings()
    app = make_celery(parse_redis_url(server.url), settings)
    q = settings.queue
    job = "sc/train/seqA_s0_f00048"
    publish_jobs_one_by_one(app, [job], q)
    publish_jobs(app, [job], q)
    old, new = _entries(r, q)
    assert _normalized(new) == _normalized(old)
    assert job_of_task(new["headers"]["id"]) == job and new["headers"]["id"] != old["headers"]["id"]
    body = json.loads(base64.b64decode(new["body"]))
    assert body[0] == [job] and body[1] == {}
    # The fast template agrees with the message built field by field, for awkward ids.
    with app.connection_for_write() as conn:
        ch = conn.default_channel
        fast = TaskMessages(app, ch, q)
        assert fast.template is not None  # the template path is the one in use
        for odd in ("a/b/it's_s0_f00000", "a/b/back\\slash", "a/b/ünï_s1_f00048", "x" * 1500,
                    'a/b/"quoted"', "a/b/%s%%_s0_f00000", "a/b/tab\tname"):  # fmt: skip
            tid, tag = f"{odd}#0123456789ab", str(uuid.uuid4())
            assert json.loads(fast._fast(odd, tid, tag)) == json.loads(
                task_message(app, ch, odd, q, task_id=tid, delivery_tag=tag)
            )
            assert (
                json.loads(fast(odd))["headers"]["argsrepr"]
                == json.loads(task_message(app, ch, odd, q))["headers"]["argsrepr"]
            )


def test_batched_messages_are_consumable_by_kombu(server: EmbeddedRedis, r: redis.Redis) -> None:
    settings = FarmSettings()
    app = make_celery(parse_redis_url(server.url), settings)
    ids = [f"sc/train/seq{i:03d}_s0_f00000" for i in range(1203)]
    assert publish_jobs(app, ids, settings.queue, batch=500) == len(ids)
    assert r.llen(settings.queue) == len(ids)
    got = []
    with app.connection_for_read() as conn:
        sq = conn.SimpleQueue(settings.queue)
        while True:
            try:
                msg = sq.get(timeout=0.5)
            except sq.Empty:
                break
            args, kwargs, _embed = msg.decode()
            assert msg.headers["task"] == TASK_NAME and kwargs == {}
            assert job_of_task(msg.headers["id"]) == args[0]
            got.append(args[0])
            msg.ack()
        sq.close()
    assert got == ids  # every message once, in the order published


def test_a_real_worker_runs_each_batched_message_exactly_once(tmp_path: Path) -> None:
    """Jobs whose sequence could not be read at planning fail at once as bad input, so a
    real ``farm worker`` (Celery prefork) goes through them in seconds."""
    srv = start_redis(tmp_path / "redis")
    # No reconciliation during the test: it could only add (harmless) duplicates.
    settings = FarmSettings(lease_s=10.0, reconcile_grace_s=3600.0)
    try:
        led = Ledger(srv.client(), settings)
        app = make_celery(parse_redis_url(srv.url), settings)
        run = RunSettings(
            name="pub", dataset_root=tmp_path / "d", smpl_dir=tmp_path / "m",
            output_root=tmp_path / "out",
        )  # fmt: skip
        why = "sequenceFiles/train/broken.pkl, key 'poses': expected an (N, 72) array"
        jobs = [make_job(run, "train", f"broken{i // 10}", 0, i % 10, i % 10 + 1, 10,
                         plan_error=why) for i in range(120)]  # fmt: skip
        publish = JobPublisher(app, settings.queue)
        res = submit_run(led, run, publish, plan=_plan_of(run, jobs), batch=50)
        assert len(res.added) == 120 and srv.client().llen(settings.queue) == 120
        # Submitting again adds and publishes nothing.
        again = submit_run(led, run, publish, plan=_plan_of(run, jobs), batch=50)
        assert again.added == [] and srv.client().llen(settings.queue) == 120
        assert broker_job_ids(led.r, settings.queue) == set(res.added)
        w = start_worker(srv.url, "pub-worker", settings, tmp_path / "logs")
        try:
            wait_for(
                lambda: led.summary("pub").by_state["failed"] == 120,
                120,
                f"the worker to fail every job (log: {w.log_path})",
            )
            fields = led.worker_fields("pub-worker")
        finally:
            stop_workers(w)
        recs = led.jobs(res.added)
        assert all(rec.failure_class == "bad_input" and rec.attempts == 1 for rec in recs)
        assert fields["tasks_seen"] == "120"  # each message delivered once
        events = [e.type for e in led.events("pub", count=10_000)]
        assert "dropped" not in events
        assert srv.client().llen(settings.queue) == 0 and srv.client().hlen("unacked") == 0
    finally:
        srv.close()


def _plan_of(run: RunSettings, jobs: list):  # noqa: ANN202
    from farm.scheduler.plan import Plan

    return Plan(run=run, jobs=jobs, tracks=1, sequences=1)


def test_a_publisher_dying_between_batches_is_repaired_by_reconciliation(
    server: EmbeddedRedis, r: redis.Redis
) -> None:
    settings = FarmSettings(reconcile_grace_s=0.0)
    led = Ledger(r, settings)
    app = make_celery(parse_redis_url(server.url), settings)
    jobs = [make_job(RUN, "train", "seqA", 0, 48 * i, 48 * i + 40, 10_000) for i in range(120)]
    calls = []

    def dying(ids: list[str]) -> None:
        calls.append(ids)
        if len(calls) == 2:
            raise ConnectionError("publisher lost")
        publish_jobs(app, ids, settings.queue)

    with pytest.raises(ConnectionError):
        submit_run(led, RUN, dying, plan=_plan_of(RUN, jobs), batch=50)
    # The ledger had the second batch before its messages: queued, not in the broker.
    # (The third may have been written, and sent, while the second was being sent.)
    queued = {i for i, _ in led.state_members(RUN.name, JobState.QUEUED)}
    present = broker_job_ids(r, settings.queue)
    assert len(queued) in (100, 120) and set(calls[1]) <= queued
    assert set(calls[0]) <= present <= queued and not present & set(calls[1])
    maint = Maintenance(led, JobPublisher(app, settings.queue), settings)
    assert sorted(maint.reconcile(force=True)) == sorted(queued - present)
    # Submitting again adds what is left (and publishes only that).
    res = submit_run(led, RUN, JobPublisher(app, settings.queue), plan=_plan_of(RUN, jobs))
    assert len(res.added) == 120 - len(queued)
    assert broker_job_ids(r, settings.queue) == {j.job_id for j in jobs}
    assert r.llen(settings.queue) == 120
