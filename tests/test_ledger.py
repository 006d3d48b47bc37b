"""The Redis ledger against a real redis-server: transitions, fencing, reaper, caps."""

from __future__ import annotations

import json
import threading
import time
import uuid
from pathlib import Path

import pytest
import redis

from farm.contract import FailureClass
from farm.scheduler.ledger import LOST_TOO_OFTEN, JobState, Ledger, LedgerError
from farm.scheduler.plan import PlannedJob, RunSettings, make_job
from farm.settings import FarmSettings

pytestmark = pytest.mark.redis


def _ledger(r: redis.Redis, **kw: object) -> Ledger:
    base = {"lease_s": 30.0, "attempt_cap": 3, "lost_cap": 5}
    base.update(kw)
    return Ledger(r, FarmSettings(**base))  # type: ignore[arg-type]


RUN = RunSettings(name="t1", dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=Path("/o"))


def _jobs(
    n: int, run: RunSettings = RUN, split: str = "train", seq: str = "seqA"
) -> list[PlannedJob]:
    return [make_job(run, split, seq, 0, 100 * i, 100 * i + 100, 10_000) for i in range(n)]


def _one_queued_job(led: Ledger) -> PlannedJob:
    """Create :data:`RUN` in ``led`` with one job, queued; that job."""
    led.create_run(RUN)
    (job,) = _jobs(1)
    led.add_jobs([job], enqueue=True)
    return job


def _token() -> str:
    return uuid.uuid4().hex


def _running(led: Ledger, jid: str, worker: str = "w1") -> str:
    tok = _token()
    res = led.claim(jid, worker, tok)
    assert res.ok, res
    return tok


def test_planning_is_idempotent_and_counted(r: redis.Redis) -> None:
    led = _ledger(r)
    assert led.create_run(RUN) is True
    assert led.create_run(RUN) is False
    jobs = _jobs(5)
    added = led.add_jobs(jobs)
    assert added == [j.job_id for j in jobs]
    assert led.add_jobs(jobs) == []  # planning the same run again adds nothing
    assert led.add_jobs(jobs, enqueue=True) == []
    assert led.counts("t1")["planned"] == 5
    s = led.summary("t1")
    assert s.total == 5 and s.by_sequence == {"train/seqA": {"planned": 5}}
    rec = led.job(jobs[2].job_id)
    assert rec is not None and rec.state is JobState.PLANNED
    assert rec.spec == jobs[2].spec and rec.segment_end == 300 and rec.frames_expected == 100
    assert led.get_run("t1") == RUN
    assert led.runs() == ["t1"]


def test_a_run_resubmitted_with_other_settings_is_refused(r: redis.Redis) -> None:
    led = _ledger(r)
    led.create_run(RUN)
    with pytest.raises(LedgerError, match="already exists with other settings"):
        led.create_run(RUN.model_copy(update={"frame_limit": 7}))


def test_full_cycle_with_events_and_attempts(r: redis.Redis) -> None:
    led = _ledger(r)
    led.create_run(RUN)
    (job,) = _jobs(1)
    led.add_jobs([job])
    assert led.enqueue([job.job_id]) == [job.job_id]
    assert led.enqueue([job.job_id]) == []  # already queued
    tok = _running(led, job.job_id)
    assert led.heartbeat(job.job_id, tok, frames_done=2, frames_expected=100)
    rec = led.job(job.job_id)
    assert rec and rec.state is JobState.RUNNING and rec.owner == "w1" and rec.frames_done == 2
    assert rec.lease_deadline and rec.lease_deadline > led.server_time() + 20
    follow = make_job(RUN, "train", "seqA", 0, 48, 100, 10_000, previous=job.job_id)
    ok, created, _ = led.complete(
        job.job_id,
        tok,
        {"stop_reason": "blanket_fell_off", "stop_frame": 31, "frames_done": 31},
        follow_up=follow,
    )
    assert ok and created == follow.job_id
    # A retried completion with the same token is accepted and creates nothing new.
    assert led.complete(job.job_id, tok, {}, follow_up=follow)[:2] == (True, follow.job_id)
    rec = led.job(job.job_id)
    assert rec and rec.state is JobState.SUCCEEDED and rec.stop_frame == 31 and rec.token is None
    assert rec.follow_up == follow.job_id
    f = led.job(follow.job_id)
    assert f and f.state is JobState.QUEUED and f.previous == job.job_id
    (a,) = led.attempts(job.job_id)
    assert a.outcome == "succeeded" and a.token == tok and a.ended_at and a.frames_done == 31
    kinds = [(e.type, e.fields.get("to")) for e in led.job_events("t1", job.job_id)]
    assert kinds == [
        ("planned", "planned"),
        ("queued", "queued"),
        ("claimed", "running"),
        ("succeeded", "succeeded"),
    ]
    assert led.counts("t1") == {
        "planned": 0,
        "queued": 1,
        "running": 0,
        "succeeded": 1,
        "failed": 0,
        "excluded": 0,
    }


def test_fencing_a_stale_token_is_refused(r: redis.Redis) -> None:
    led = _ledger(r, lease_s=0.3)
    job = _one_queued_job(led)
    old = _running(led, job.job_id, "w-old")
    # A duplicate message while the lease is live: refused, names the owner.
    dup = led.claim(job.job_id, "w-dup", _token())
    assert not dup.ok and dup.reason == "owned" and dup.detail == "w-old"
    time.sleep(0.45)
    # The lease expired: a redelivery takes over without waiting for the reaper.
    new = _token()
    res = led.claim(job.job_id, "w-new", new)
    assert res.ok and res.attempt == 2
    assert not led.heartbeat(job.job_id, old)
    assert not led.complete(job.job_id, old, {"stop_reason": "end_of_sequence"}).accepted
    assert led.fail(job.job_id, old, FailureClass.RENDER, "late") is None
    assert not led.release(job.job_id, old, "late")
    assert led.heartbeat(job.job_id, new)
    assert led.complete(job.job_id, new, {"stop_reason": "end_of_sequence"})[0]
    a1, a2 = led.attempts(job.job_id)
    assert (a1.outcome, a1.failure_class, a1.infrastructure) == ("lost", "lost_worker", True)
    assert a2.outcome == "succeeded" and a2.worker == "w-new"
    rec = led.job(job.job_id)
    assert rec and rec.infra_failures == 1 and rec.content_failures == 0


def test_reaper_requeues_expired_leases_as_infrastructure_failures(r: redis.Redis) -> None:
    led = _ledger(r, lease_s=0.3)
    led.create_run(RUN)
    jobs = _jobs(3)
    led.add_jobs(jobs, enqueue=True)
    toks = [_running(led, j.job_id) for j in jobs]
    assert led.reap() == ([], [])  # nothing expired yet
    # Job 0 keeps renewing; jobs 1 and 2 go silent.
    for _ in range(3):
        time.sleep(0.15)
        assert led.heartbeat(jobs[0].job_id, toks[0])
    requeued, failed = led.reap()
    assert sorted(requeued) == sorted([jobs[1].job_id, jobs[2].job_id]) and failed == []
    assert led.state(jobs[0].job_id) is JobState.RUNNING
    for j in jobs[1:]:
        rec = led.job(j.job_id)
        assert rec and rec.state is JobState.QUEUED and rec.infra_failures == 1
        assert rec.content_failures == 0 and rec.owner is None
        (a,) = led.attempts(j.job_id)
        assert a.outcome == "lost" and a.infrastructure
    assert led.reap() == ([], [])  # reaping twice does nothing
    assert [e.type for e in led.job_events("t1", jobs[1].job_id)][-1] == "lost"


def test_a_job_lost_too_often_is_failed_and_flagged(r: redis.Redis) -> None:
    led = _ledger(r, lease_s=0.1, lost_cap=3)
    job = _one_queued_job(led)
    for i in range(3):
        _running(led, job.job_id, f"w{i}")
        time.sleep(0.15)
        requeued, failed = led.reap()
        if i < 2:
            assert requeued == [job.job_id]
        else:
            assert failed == [job.job_id]
    rec = led.job(job.job_id)
    assert rec and rec.state is JobState.FAILED and rec.flag == LOST_TOO_OFTEN
    assert rec.failure_class == "lost_worker" and "lost 3 times" in rec.message
    assert rec.content_failures == 0 and rec.attempts == 3


def test_content_failures_use_the_attempt_cap_and_infrastructure_does_not(r: redis.Redis) -> None:
    led = _ledger(r, attempt_cap=3, lost_cap=10)
    job = _one_queued_job(led)
    seq = [
        (FailureClass.SIMULATION, JobState.QUEUED),
        (FailureClass.OUT_OF_MEMORY, JobState.QUEUED),  # infrastructure: not counted
        (FailureClass.KILLED, JobState.QUEUED),
        (FailureClass.STORAGE, JobState.QUEUED),
        (FailureClass.RENDER, JobState.QUEUED),
        (FailureClass.TIMEOUT, JobState.QUEUED),
        (FailureClass.INTERNAL, JobState.FAILED),  # third content failure
    ]
    for cls, expected in seq:
        tok = _running(led, job.job_id)
        assert led.fail(job.job_id, tok, cls, f"{cls} happened") is expected
    rec = led.job(job.job_id)
    assert rec and rec.content_failures == 3 and rec.infra_failures == 4 and rec.attempts == 7
    assert rec.failure_class == "internal" and rec.message == "internal happened"
    outcomes = [(a.failure_class, a.infrastructure) for a in led.attempts(job.job_id)]
    assert outcomes[1] == ("out_of_memory", True) and outcomes[0] == ("simulation", False)
    # A person requeues it: the history is cleared and it can run again.
    assert led.requeue([job.job_id]) == [job.job_id]
    rec = led.job(job.job_id)
    assert rec and rec.state is JobState.QUEUED and rec.content_failures == 0
    assert rec.failure_class is None and len(led.attempts(job.job_id)) == 7


def test_bad_input_fails_at_once(r: redis.Redis) -> None:
    led = _ledger(r)
    job = _one_queued_job(led)
    tok = _running(led, job.job_id)
    msg = "/d/seqA.pkl, key 'poses': expected an (N, 72) array"
    assert led.fail(job.job_id, tok, FailureClass.BAD_INPUT, msg) is JobState.FAILED
    rec = led.job(job.job_id)
    assert rec and rec.failure_class == "bad_input" and rec.message == msg and rec.attempts == 1


def test_release_hands_the_job_back_without_counting(r: redis.Redis) -> None:
    led = _ledger(r)
    job = _one_queued_job(led)
    tok = _running(led, job.job_id)
    assert led.release(job.job_id, tok, "worker shutting down (SIGTERM)")
    rec = led.job(job.job_id)
    assert rec and rec.state is JobState.QUEUED and rec.infra_failures == 0
    assert rec.content_failures == 0
    assert led.attempts(job.job_id)[0].outcome == "released"
    assert led.claim(job.job_id, "w2", _token()).ok


def test_exclusion_stops_the_owner_and_requeue_brings_it_back(r: redis.Redis) -> None:
    led = _ledger(r)
    led.create_run(RUN)
    jobs = _jobs(2)
    led.add_jobs(jobs, enqueue=True)
    tok = _running(led, jobs[0].job_id)
    assert (
        led.exclude(jobs[0].job_id, "ground truth error", note="legs swapped", who="ana")
        == "running"
    )
    assert not led.heartbeat(jobs[0].job_id, tok)  # the owner is told to stop
    assert not led.claim(jobs[0].job_id, "w2", _token()).ok
    rec = led.job(jobs[0].job_id)
    assert rec and rec.state is JobState.EXCLUDED and rec.excluded
    assert (rec.exclude_reason, rec.exclude_note, rec.excluded_by) == (
        "ground truth error",
        "legs swapped",
        "ana",
    )
    assert led.exclude(jobs[1].job_id, "duplicate") == "queued"
    assert led.counts("t1")["excluded"] == 2
    assert led.requeue([jobs[0].job_id]) == [jobs[0].job_id]
    assert led.state(jobs[0].job_id) is JobState.QUEUED
    with pytest.raises(LedgerError):
        led.exclude("t1/train/nope", "x")


def test_a_corrupt_exclusion_record_still_excludes_and_reads(r: redis.Redis) -> None:
    """An exclusion whose stored JSON does not parse (a hand edit, a truncated write)
    neither fails the job nor the reads that list it: the video stays excluded, as
    ``unreadable`` with the stored text as its note."""
    led = _ledger(r)
    led.create_run(RUN)
    jobs = _jobs(2)
    led.add_jobs(jobs, enqueue=True)
    led.exclude(jobs[0].job_id, "duplicate", who="ana")
    key = led._exclusions_key(jobs[0].job_id.split("/", 1)[0])
    r.hset(key, jobs[0].job_id, '{"reason": "dupl')  # cut short
    r.hset(key, jobs[1].job_id, "[1, 2]")  # JSON, not an object
    recs = led.jobs([j.job_id for j in jobs])
    assert [x.exclude_reason for x in recs] == ["unreadable", "unreadable"]
    assert recs[0].exclude_note == '{"reason": "dupl' and recs[0].excluded


def test_concurrent_claims_give_exactly_one_owner(server: object, r: redis.Redis) -> None:
    led = _ledger(r)
    led.create_run(RUN)
    jobs = _jobs(20)
    led.add_jobs(jobs, enqueue=True)
    wins: dict[str, list[str]] = {j.job_id: [] for j in jobs}
    barrier = threading.Barrier(8)

    def contend(w: int) -> None:
        mine = _ledger(server.client())  # type: ignore[attr-defined]
        barrier.wait()
        for j in jobs:
            if mine.claim(j.job_id, f"w{w}", _token()).ok:
                wins[j.job_id].append(f"w{w}")

    threads = [threading.Thread(target=contend, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(len(v) == 1 for v in wins.values()), wins
    assert led.counts("t1")["running"] == 20
    assert all(led.job(j.job_id).attempts == 1 for j in jobs)  # type: ignore[union-attr]


def test_summary_lists_and_paging(r: redis.Redis) -> None:
    led = _ledger(r)
    led.create_run(RUN)
    a = _jobs(30, seq="seqA")
    b = _jobs(20, split="test", seq="seqB")
    led.add_jobs(a + b, batch=7)
    led.enqueue([j.job_id for j in b])
    tok = _running(led, b[0].job_id)
    led.complete(b[0].job_id, tok, {"stop_reason": "end_of_sequence"})
    s = led.summary("t1")
    assert s.total == 50 and not s.done
    assert s.by_split == {"train": {"planned": 30}, "test": {"queued": 19, "succeeded": 1}}
    assert s.by_sequence["test/seqB"] == {"queued": 19, "succeeded": 1}
    page1 = led.list_jobs("t1", JobState.PLANNED, offset=0, limit=12)
    page2 = led.list_jobs("t1", JobState.PLANNED, offset=12, limit=100)
    assert len(page1) == 12 and len(page2) == 18 and not set(page1) & set(page2)
    everything = list(led.iter_jobs("t1", page=8))
    assert sorted(everything) == sorted(j.job_id for j in a + b)
    assert len(led.jobs(everything)) == 50
    evs = led.events("t1", count=10)
    more = led.events("t1", after=evs[-1].id, count=10)
    assert len(evs) == 10 and len(more) == 10

    def stream_id(event_id: str) -> tuple[int, int]:  # "ms-seq": compare as numbers
        ms, seq = event_id.split("-")
        return int(ms), int(seq)

    assert stream_id(evs[-1].id) < stream_id(more[0].id)
    assert not {e.id for e in evs} & {e.id for e in more}


def _check(suspect: bool) -> str:
    """A result's JSON with a ground-truth check (the ledger stores it as ``result``)."""
    check = {
        "threshold": 0.1, "evidence_frames": 20, "missing_frames": 2,
        "over_frames": 9 if suspect else 0, "median_error": 0.3 if suspect else 0.01,
        "over_share": 0.45 if suspect else 0.0, "worst_frames": [12, 13, 11],
        "worst_errors": [0.9, 0.8, 0.7] if suspect else [0.02, 0.02, 0.01],
        "suspect": suspect, "reason": "off the detections" if suspect else "",
    }  # fmt: skip
    return json.dumps({"video": "v", "ground_truth": check})


def test_gt_suspects_are_counted_while_succeeded_and_the_last_completion_decides(
    r: redis.Redis,
) -> None:
    """A completion with gt_suspect "1" counts in the run's summary and index; leaving
    succeeded (exclusion) stops it, an inclusion restores it, and a re-run (excluded,
    re-queued, completed again) counts by its new verdict alone."""
    led = _ledger(r)
    led.create_run(RUN)
    jobs = _jobs(4)
    ids = [j.job_id for j in jobs]
    led.add_jobs(jobs, enqueue=True)

    def complete(jid: str, fields: dict) -> None:
        assert led.complete(jid, _running(led, jid), {"frames_done": 10, **fields})[0]

    complete(ids[0], {"gt_suspect": True, "result": _check(True)})
    complete(ids[1], {"gt_suspect": True, "result": _check(True)})
    complete(ids[2], {"gt_suspect": False, "result": _check(False)})
    tok = _running(led, ids[3])  # a failed attempt records gt_suspect "0": not counted
    led.fail(ids[3], tok, FailureClass.RENDER, "boom", fields={"gt_suspect": False}, final=True)
    s = led.summary("t1")
    assert s.gt_suspect == 2 and s.by_state["succeeded"] == 3
    assert led.gt_suspects("t1") == ids[:2]  # in the order they succeeded
    assert led.gt_suspects("t1", offset=1, limit=1) == ids[1:2]
    rec = led.job(ids[0])
    assert rec and rec.gt_suspect and rec.raw["gt_suspect"] == "1"
    gt = rec.ground_truth
    assert gt is not None and gt.suspect and gt.worst_frames == [12, 13, 11]
    ok = led.job(ids[2])
    assert ok and not ok.gt_suspect and ok.ground_truth is not None
    assert not ok.ground_truth.suspect
    failed = led.job(ids[3])
    assert failed and not failed.gt_suspect and failed.ground_truth is None
    (ev,) = [e for e in led.job_events("t1", ids[0]) if e.type == "succeeded"]
    assert ev.fields["gt_suspect"] == "1"
    # An operator excludes a suspect: no longer a succeeded suspect; included back: again.
    assert led.exclude(ids[0], "gt_error", who="ana") == "succeeded"
    assert led.summary("t1").gt_suspect == 1 and led.gt_suspects("t1") == ids[1:2]
    assert led.include(ids[0], who="ana") == "succeeded"
    assert led.summary("t1").gt_suspect == 2
    # Re-run: excluded, re-queued (queued: not counted), completed again, not suspect.
    led.exclude(ids[0], "other", who="ana")
    assert led.requeue([ids[0]]) == [ids[0]]
    assert led.summary("t1").gt_suspect == 1
    complete(ids[0], {"gt_suspect": False, "result": _check(False)})
    assert led.summary("t1").gt_suspect == 1 and led.gt_suspects("t1") == ids[1:2]
    rec = led.job(ids[0])
    assert rec and not rec.gt_suspect and rec.ground_truth and not rec.ground_truth.suspect
    # A re-run that is suspect again counts again; one whose result has no verdict
    # (no gt_suspect field) does not inherit the previous one.
    led.exclude(ids[1], "other")
    led.requeue([ids[1]])
    complete(ids[1], {"result": json.dumps({"video": "v"})})
    assert led.summary("t1").gt_suspect == 0 and led.gt_suspects("t1") == []
    rec = led.job(ids[1])
    assert rec and not rec.gt_suspect and rec.ground_truth is None
    led.exclude(ids[1], "other")
    led.requeue([ids[1]])
    complete(ids[1], {"gt_suspect": True, "result": _check(True)})
    assert led.summary("t1").gt_suspect == 1 and led.gt_suspects("t1") == [ids[1]]


def test_worker_registry(r: redis.Redis) -> None:
    led = _ledger(r)
    led.register_worker("gpu-box-1", {"device": "optix", "gpu": 0, "pid": 42})
    led.set_worker_job("gpu-box-1", "t1/train/x_s0_f00000")
    led.worker_heartbeat("gpu-box-1")
    (w,) = led.workers()
    assert w.name == "gpu-box-1" and w.fields["device"] == "optix"
    assert w.current_job == "t1/train/x_s0_f00000"
    assert abs(w.heartbeat_at - time.time()) < 5
    led.unregister_worker("gpu-box-1")
    assert led.workers() == []


def test_a_failed_job_waits_out_its_back_off_in_the_ledger(r: redis.Redis) -> None:
    """Not claimable before it is due, not re-published by reconciliation meanwhile,
    published by the maintenance when due; a person's requeue skips the wait; the
    success of a later attempt clears the earlier failure."""
    from farm.contract import FailureClass
    from farm.scheduler.maintenance import Maintenance

    led = _ledger(r, reconcile_grace_s=0.0)
    job = _one_queued_job(led)
    published: list[str] = []
    maint = Maintenance(led, published.extend, led.settings)
    tok = _running(led, job.job_id)
    state = led.fail(job.job_id, tok, FailureClass.RENDER, "flaky", backoff_s=1.5)
    assert state is JobState.QUEUED
    rec = led.job(job.job_id)
    assert rec is not None and rec.failure_class == "render"
    early = led.claim(job.job_id, "w2", _token())
    assert (early.ok, early.reason) == (False, "not_yet"), early
    assert maint.publish_due_retries() == [] and maint.reconcile(force=True) == []
    time.sleep(1.6)
    assert maint.publish_due_retries() == [job.job_id] and published == [job.job_id]
    assert maint.publish_due_retries() == [], "published once"
    tok2 = _running(led, job.job_id, "w2")
    fields = {"stop_reason": "completed", "frames_done": 1, "result": "{}"}
    assert led.complete(job.job_id, tok2, fields)[0]
    done = led.job(job.job_id)
    assert done is not None and done.failure_class is None and done.message == ""

    # A requeue by a person does not wait for the back-off.
    (other,) = _jobs(1, seq="seqB")
    led.add_jobs([other], enqueue=True)
    tok3 = _running(led, other.job_id)
    led.fail(other.job_id, tok3, FailureClass.STORAGE, "disk", backoff_s=600)
    assert led.claim(other.job_id, "w3", _token()).reason == "not_yet"
    assert led.enqueue([other.job_id], from_states=[JobState.QUEUED], reset=True)
    assert led.claim(other.job_id, "w3", _token()).ok


def test_reaping_holds_for_one_lease_after_the_ledger_was_out_of_reach(r: redis.Redis) -> None:
    led = _ledger(r, lease_s=1.0, heartbeat_s=0.25, reaper_interval_s=0.1)
    job = _one_queued_job(led)
    _running(led, job.job_id)
    assert led.reap() == ([], []) and led.reap_held_until is None  # stamps the ledger
    time.sleep(1.2)  # no reaper for longer than the gap, and the lease ran out
    assert led.reap() == ([], []), "held: the owner may be alive and reconnecting"
    assert led.reap_held_until is not None
    takeover = led.claim(job.job_id, "w9", _token())
    assert takeover.reason == "owned", "a redelivery cannot take it either"
    reaped: list[str] = []
    end = time.monotonic() + 1.5
    while time.monotonic() < end and not reaped:  # reapers back at their usual pace
        reaped += led.reap()[0]
        time.sleep(0.05)
    assert reaped == [job.job_id], "after one lease the dead owner's job goes"


def test_exclusions_are_the_operators_records_and_keep_their_history(r: redis.Redis) -> None:
    """The run's exclusions (a control key) hold who excluded what and why; a second
    exclusion replaces the record and the history says what it replaced; a requeue or
    an inclusion ends it."""
    led = _ledger(r)
    led.create_run(RUN)
    jobs = _jobs(3)
    led.add_jobs(jobs, enqueue=True)
    a, b, c = (j.job_id for j in jobs)
    led.exclude(a, "cloth_failure", note="through the knee", who="ana")
    led.exclude(a, "gt_error", note="legs swapped", who="bo")
    led.exclude(b, "other", who="ana")
    xs = led.exclusions("t1")
    assert set(xs) == {a, b}
    assert (xs[a].reason, xs[a].note, xs[a].by, xs[a].previous) == (
        "gt_error", "legs swapped", "bo", "queued"
    )  # fmt: skip
    assert (xs[a].split, xs[a].video) == (jobs[0].spec.split, jobs[0].video)
    events = [e for e in led.job_events("t1", a) if e.type == "excluded"]
    assert [e.fields["who"] for e in events] == ["ana", "bo"]
    assert events[1].fields["replaces"] == "cloth_failure by ana: through the knee"
    assert led.run_stats("t1").excluded_by_reason == {"gt_error": 1, "other": 1}
    assert led.include(a, who="cy") == "queued"
    assert led.requeue([b]) == [b]
    assert led.exclusions("t1") == {}
    rec = led.job(a)
    assert rec and not rec.excluded and rec.exclude_reason is None
    with pytest.raises(LedgerError, match="not excluded"):
        led.include(c)
