"""``farm status / requeue / exclude / include / logs`` against a real redis-server.

The ledger state is built through the ledger's own scripts (claim, heartbeat,
complete, fail), exactly the calls a worker makes, so the commands read what a real
run leaves behind. Re-queues are checked in the Celery broker's own lists.
"""

from __future__ import annotations

import json
import os
import time
import uuid
from pathlib import Path

import pytest
import redis
from typer.testing import CliRunner

from farm.broker.celery_app import broker_job_ids
from farm.broker.embedded_redis import EmbeddedRedis
from farm.cli import app
from farm.contract import FailureClass
from farm.operator.actions import default_operator
from farm.scheduler.ledger import JobState, Ledger
from farm.scheduler.plan import RunSettings, make_job
from farm.settings import FarmSettings
from farm.storage.paths import attempt_log_path

pytestmark = pytest.mark.redis

RUN = "cli"


@pytest.fixture()
def runner() -> CliRunner:
    return CliRunner()


def farm(runner: CliRunner, server: EmbeddedRedis, *args: str) -> tuple[int, str, str]:
    res = runner.invoke(app, [*args, "--redis", server.url], env={"COLUMNS": "220"})
    return res.exit_code, res.stdout, res.stderr


def _claim(led: Ledger, job_id: str, worker: str = "w1") -> str:
    tok = uuid.uuid4().hex
    assert led.claim(job_id, worker, tok).ok
    return tok


class Fixture:
    """A run mid-way: one video of each state, a worker, a Blender log."""

    def __init__(self, r: redis.Redis, out: Path):
        self.led = Ledger(r, FarmSettings())
        self.run = RunSettings(
            name=RUN, dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=out
        )
        self.led.create_run(self.run)
        j = {
            "done": make_job(self.run, "train", "seqA", 0, 0, 40, 40),
            "sim": make_job(self.run, "train", "seqA", 0, 48, 90, 90),
            "bad": make_job(self.run, "train", "seqB", 1, 0, 40, 40),
            "run": make_job(self.run, "validation", "seqC", 0, 0, 40, 40),
            "wait": make_job(self.run, "validation", "seqC", 1, 0, 40, 40),
            "excl": make_job(self.run, "test", "seqD", 0, 0, 40, 40),
        }
        self.ids = {k: v.job_id for k, v in j.items()}
        self.led.add_jobs(j.values(), enqueue=True)
        led = self.led
        # done: succeeded with 31 frames (the blanket fell off at frame 31).
        tok = _claim(led, self.ids["done"])
        assert led.complete(
            self.ids["done"],
            tok,
            {"stop_reason": "blanket_fell_off", "stop_frame": 31, "frames_done": 31,
             "timings": {"simulate_s": 12.5, "render_s": 30.25}},
        )[0]  # fmt: skip
        # sim: three simulation failures use up the attempt cap; each attempt logs.
        self.log_lines = []
        for n in range(1, 4):
            tok = _claim(led, self.ids["sim"])
            log = attempt_log_path(out, RUN, "train", "seqA_s0_f00048", n)
            log.parent.mkdir(parents=True, exist_ok=True)
            lines = [f"attempt {n} line {i}" for i in range(100)]
            log.write_text("\n".join(lines) + "\n")
            self.log_lines.append(lines)
            state = led.fail(
                self.ids["sim"], tok, FailureClass.SIMULATION, f"cloth blew up (try {n})",
                fields={"log": str(log)},
            )  # fmt: skip
        assert state is JobState.FAILED
        # bad: a validation error fails at once.
        tok = _claim(led, self.ids["bad"])
        assert led.fail(self.ids["bad"], tok, FailureClass.BAD_INPUT, "seqB.pkl: key 'poses'")
        # run: rendering, 12 of 40 frames done.
        self.run_token = _claim(led, self.ids["run"], "w1")
        assert led.heartbeat(self.ids["run"], self.run_token, frames_done=12, frames_expected=40)
        # excl: failed, then excluded by a person.
        tok = _claim(led, self.ids["excl"])
        assert led.fail(self.ids["excl"], tok, FailureClass.RENDER, "render failed", final=True)
        led.exclude(self.ids["excl"], "gt_error", note="pose flips", who="carol")
        led.register_worker("w1", {"host": "gpu-box-1", "device": "cuda", "gpu": 0})
        led.set_worker_job("w1", self.ids["run"])


@pytest.fixture()
def fx(r: redis.Redis, tmp_path: Path) -> Fixture:
    return Fixture(r, tmp_path / "out")


def test_status_json_counts_frames_workers_failures(
    runner: CliRunner, server: EmbeddedRedis, fx: Fixture
) -> None:
    code, out, err = farm(runner, server, "status", "--json")
    assert code == 0, err
    st = json.loads(out)
    assert st["run"] == RUN and st["total"] == 6 and st["done"] is False
    assert st["by_state"] == {
        "planned": 0, "queued": 1, "running": 1, "succeeded": 1, "failed": 2, "excluded": 1,
    }  # fmt: skip
    # Frames: the finished video's 31, plus 12 of the running job's 40, plus 40 queued.
    assert st["frames_done"] == 31 + 12
    assert st["frames_expected"] == 31 + 40 + 40
    splits = {g["name"]: g for g in st["splits"]}
    assert splits["train"]["jobs"] == {"succeeded": 1, "failed": 2}
    assert splits["validation"]["jobs"] == {"running": 1, "queued": 1}
    assert splits["test"]["jobs"] == {"excluded": 1}
    seqs = {g["name"]: g["total"] for g in st["sequences"]}
    assert seqs == {"train/seqA": 2, "train/seqB": 1, "validation/seqC": 2, "test/seqD": 1}
    assert st["failed_by_class"] == {"simulation": 1, "bad_input": 1}
    assert st["excluded_by_reason"] == {"gt_error": 1}
    recent = [(f["job"], f["type"], f["failure_class"]) for f in st["recent_failures"]]
    assert recent[0] == (fx.ids["excl"], "failed", "render")  # newest first
    assert (fx.ids["sim"], "retry", "simulation") in recent
    assert (fx.ids["sim"], "failed", "simulation") in recent
    (w,) = st["workers"]
    assert w["name"] == "w1" and w["device"] == "cuda" and w["gpu"] == "0"
    assert (w["jobs_done"], w["jobs_failed"], w["frames_written"]) == (0, 0, 0)
    assert w["uptime_s"] is not None and w["uptime_s"] >= 0
    assert w["current_job"] == fx.ids["run"] and w["alive"] is True
    assert st["throughput"]["jobs"] == 1 and st["throughput"]["frames"] == 31
    assert st["eta_s"] is not None and st["eta_s"] > 0


def test_status_table_and_watch_end_when_done(
    runner: CliRunner, server: EmbeddedRedis, fx: Fixture
) -> None:
    code, out, err = farm(runner, server, "status")
    assert code == 0, err
    assert "run cli: 6 jobs" in out and "frames 43/111" in out
    assert "validation/seqC" in out and "gpu-box-1" in out and "cuda:0" in out
    assert "cloth blew up (try 3)" in out and "excluded: gt_error 1" in out
    # Finish the run; --watch then draws its bars once and returns.
    led = fx.led
    assert led.complete(fx.ids["run"], fx.run_token, {"frames_done": 40})[0]
    tok = _claim(led, fx.ids["wait"])
    assert led.complete(fx.ids["wait"], tok, {"frames_done": 40})[0]
    start = time.monotonic()
    code, out, err = farm(runner, server, "status", "--watch", "--interval", "5")
    assert code == 0, err
    assert time.monotonic() - start < 5
    assert "run cli" in out and "6/6" in out and "done" in out


def test_status_and_requeue_say_when_nobody_is_working(
    runner: CliRunner, server: EmbeddedRedis, fx: Fixture
) -> None:
    """Queued jobs and no live worker: an ETA would be a lie, so both commands say it;
    ``--json`` has the flag and the run's effective settings in ``--config`` layout."""
    code, out, err = farm(runner, server, "status", "--json")
    st = json.loads(out)
    assert code == 0 and st["nobody_working"] is False, err  # w1 is alive
    assert st["settings"]["cloth"]["grid"] == fx.run.scene.cloth.grid
    assert set(st["settings"]) == {"scene", "blanket", "cloth", "render"}
    fx.led.unregister_worker("w1")
    code, out, err = farm(runner, server, "status", "--json")
    assert json.loads(out)["nobody_working"] is True
    code, out, err = farm(runner, server, "status")
    assert code == 0 and "no live worker" in " ".join(out.split()), out
    assert "ETA" not in out
    code, out, err = farm(runner, server, "requeue", "--json")
    assert code == 0 and json.loads(out)["nobody_working"] is True
    fx.led.register_worker("w2", {"host": "h"})
    code, out, err = farm(runner, server, "status", "--json")
    assert json.loads(out)["nobody_working"] is False


def test_requeue_failed_not_excluded_and_publishes(
    runner: CliRunner, server: EmbeddedRedis, fx: Fixture, r: redis.Redis
) -> None:
    queue = FarmSettings().queue
    assert broker_job_ids(r, queue) == set()
    code, out, err = farm(runner, server, "requeue", "--json")
    assert code == 0, err
    res = json.loads(out)
    assert sorted(res["queued"]) == sorted([fx.ids["sim"], fx.ids["bad"]])
    assert res["published"] == 2 and fx.ids["excl"] not in res["queued"]
    # Each is queued in the ledger and has its message in the Celery queue.
    assert broker_job_ids(r, queue) == {fx.ids["sim"], fx.ids["bad"]}
    sim = fx.led.job(fx.ids["sim"])
    assert sim and sim.state is JobState.QUEUED
    # Without --clear the history stays: one more content failure fails it again.
    assert sim.content_failures == 3 and sim.failure_class == "simulation"
    assert fx.led.state(fx.ids["excl"]) is JobState.EXCLUDED
    # Who asked is recorded, in the event and the job (default user@host).
    queued = [e for e in fx.led.job_events(RUN, fx.ids["sim"]) if e.type == "queued"]
    assert queued[-1].fields["by"] == default_operator()
    assert fx.led.r.hget(f"{fx.led.p}:job:{fx.ids['sim']}", "requeued_by") == default_operator()
    # Nothing failed any more: a second requeue moves nothing.
    code, out, _ = farm(runner, server, "requeue")
    assert code == 0 and "nothing to re-queue" in out


def test_worker_rows_report_health_from_the_registry(fx: Fixture) -> None:
    from farm.operator.views import worker_rows

    fx.led.count_worker_job("w1", succeeded=True, frames=30)
    fx.led.count_worker_job("w1", succeeded=True, frames=30)
    fx.led.count_worker_job("w1", succeeded=False)
    fx.led.set_worker_fields("w1", version_farm="0.1.0", version_blender="5.0.1")
    started = float(fx.led.worker_fields("w1")["started_at"]) / 1000
    (w,) = worker_rows(fx.led, now=started + 30)
    assert (w.jobs_done, w.jobs_failed, w.frames_written) == (2, 1, 60)
    assert w.uptime_s == 30.0 and w.frames_per_min == 120.0
    assert w.versions == {"farm": "0.1.0", "blender": "5.0.1"}


def test_requeue_records_who_asked(runner: CliRunner, server: EmbeddedRedis, fx: Fixture) -> None:
    code, out, err = farm(runner, server, "requeue", fx.ids["bad"], "--by", "dana")
    assert code == 0, err
    (ev,) = [e for e in fx.led.job_events(RUN, fx.ids["bad"]) if e.type == "queued"][-1:]
    assert ev.fields["by"] == "dana"


def test_requeue_clear_by_sequence_and_by_id(
    runner: CliRunner, server: EmbeddedRedis, fx: Fixture, r: redis.Redis
) -> None:
    code, out, err = farm(runner, server, "requeue", "--sequence", "seqA", "--clear")
    assert code == 0, err
    assert fx.ids["sim"] in out and "failure history cleared" in out
    sim = fx.led.job(fx.ids["sim"])
    assert sim and sim.state is JobState.QUEUED
    assert sim.content_failures == 0 and sim.failure_class is None and sim.message == ""
    assert len(fx.led.attempts(fx.ids["sim"])) == 3  # the attempt history is kept
    assert fx.led.state(fx.ids["bad"]) is JobState.FAILED  # other sequence: untouched
    # By id: the excluded one is refused with the reason, by video name the failed one.
    code, out, _ = farm(runner, server, "requeue", fx.ids["excl"])
    assert code == 3 and "excluded (gt_error by carol)" in out and "farm include" in out
    assert fx.led.state(fx.ids["excl"]) is JobState.EXCLUDED
    code, out, err = farm(runner, server, "requeue", "seqB_s1_f00000", "--run", RUN)
    assert code == 0, err
    assert fx.led.state(fx.ids["bad"]) is JobState.QUEUED
    assert fx.ids["bad"] in broker_job_ids(r, FarmSettings().queue)
    assert fx.ids["excl"] not in broker_job_ids(r, FarmSettings().queue)


def test_exclude_and_include_record_who_and_when(
    runner: CliRunner, server: EmbeddedRedis, fx: Fixture, r: redis.Redis
) -> None:
    before = fx.led.server_time()
    code, out, err = farm(
        runner, server, "exclude", "seqA_s0_f00000", "--reason", "cloth_failure",
        "--note", "blanket through the leg", "--by", "alice", "--json",
    )  # fmt: skip
    assert code == 0, err
    res = json.loads(out)
    assert res["previous_state"] == "succeeded" and res["state"] == "excluded"
    rec = fx.led.job(fx.ids["done"])
    assert rec and rec.state is JobState.EXCLUDED and rec.excluded
    assert (rec.exclude_reason, rec.exclude_note, rec.excluded_by) == (
        "cloth_failure", "blanket through the leg", "alice",
    )  # fmt: skip
    assert rec.excluded_at is not None and before - 1 <= rec.excluded_at <= time.time() + 1
    assert fx.led.counts(RUN)["excluded"] == 2
    # Include puts the finished video back as succeeded, recording who.
    code, out, err = farm(runner, server, "include", fx.ids["done"], "--by", "bob")
    assert code == 0, err
    assert "now succeeded, by bob" in out
    rec = fx.led.job(fx.ids["done"])
    assert rec and rec.state is JobState.SUCCEEDED and not rec.excluded
    assert rec.raw["included_by"] == "bob" and rec.exclude_reason is None
    events = [(e.type, e.fields.get("who")) for e in fx.led.job_events(RUN, fx.ids["done"])]
    assert events[-2:] == [("excluded", "alice"), ("included", "bob")]
    # Including what is not excluded is refused (a state conflict, exit status 3); a bad
    # reason is refused by name (a usage error, 2).
    code, _, err = farm(runner, server, "include", fx.ids["done"])
    assert code == 3 and "is not excluded" in err
    code, _, err = farm(runner, server, "exclude", fx.ids["done"], "--reason", "ugly")
    assert code == 2 and "cloth_failure" in err
    # Without --by, user@host is recorded. A queued job excluded and included is queued
    # again, with a message for the workers.
    code, _, err = farm(runner, server, "exclude", fx.ids["wait"], "--reason", "other")
    assert code == 0, err
    assert (fx.led.job(fx.ids["wait"]).excluded_by or "").count("@") == 1  # type: ignore[union-attr]
    code, out, err = farm(runner, server, "include", fx.ids["wait"])
    assert code == 0 and "message sent" in out, err
    assert fx.led.state(fx.ids["wait"]) is JobState.QUEUED
    assert fx.ids["wait"] in broker_job_ids(r, FarmSettings().queue)


def test_logs_show_attempts_and_the_log_tail(
    runner: CliRunner, server: EmbeddedRedis, fx: Fixture
) -> None:
    code, out, err = farm(runner, server, "logs", fx.ids["sim"], "-n", "5")
    assert code == 0, err
    assert "cloth blew up (try 1)" in out and "cloth blew up (try 3)" in out
    assert out.count("simulation") >= 3
    assert "\n".join(fx.log_lines[2][-5:]) in out  # the last attempt's last 5 lines
    assert fx.log_lines[2][-6] not in out
    code, out, err = farm(runner, server, "logs", fx.ids["sim"], "--attempt", "1", "--json")
    assert code == 0, err
    res = json.loads(out)
    assert res["log_attempt"] == 1 and res["log_tail"] == fx.log_lines[0][-40:]
    assert [a["outcome"] for a in res["attempts"]] == ["failed", "failed", "failed"]
    code, out, err = farm(runner, server, "logs", fx.ids["done"])
    assert code == 0 and "simulate 12.5 s" in out and "blanket_fell_off at frame 31" in out
    code, _, err = farm(runner, server, "logs", "nosuch_s0_f00000")
    assert code == 2 and "no video 'nosuch_s0_f00000'" in err


def test_without_a_ledger_the_error_says_what_to_give(runner: CliRunner, tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "FARM_REDIS_URL"}
    res = runner.invoke(app, ["status"], env={**env, "FARM_REDIS_URL": ""})
    assert res.exit_code == 2 and "--redis URL" in res.stderr and "--farm-out" in res.stderr
    res = runner.invoke(app, ["status", "--farm-out", str(tmp_path)])
    assert res.exit_code == 2 and "no local run under" in res.stderr


def test_farm_out_reads_an_ended_local_run(runner: CliRunner, tmp_path: Path) -> None:
    """A local run's Redis is gone after the run: the command serves its data itself,
    records itself as the owner while it does, and shuts it down cleanly after."""
    out = tmp_path / "out"
    srv = EmbeddedRedis(out / ".farm" / "redis").start()
    try:
        Fixture(srv.client(), out)
    finally:
        srv.close()  # the run is over: SHUTDOWN SAVE, redis.json gone
    info = out / ".farm" / "redis.json"
    assert not info.exists()
    res = runner.invoke(app, ["exclude", "seqA_s0_f00000", "--reason", "other", "--by", "dora",
                              "--farm-out", str(out)])  # fmt: skip
    assert res.exit_code == 0, res.stderr
    assert not info.exists()  # released again
    res = runner.invoke(app, ["status", "--json", "--farm-out", str(out)])
    assert res.exit_code == 0, res.stderr
    st = json.loads(res.stdout)
    assert st["by_state"]["excluded"] == 2  # the exclusion was persisted
    # While a run is live, the commands use its server (recorded in redis.json).
    srv = EmbeddedRedis(out / ".farm" / "redis").start()
    try:
        srv.write_info(info, owner_pid=os.getpid(), run=RUN)
        res = runner.invoke(app, ["include", "seqA_s0_f00000", "--farm-out", str(out)])
        assert res.exit_code == 0, res.stderr
        assert Ledger(srv.client()).state(f"{RUN}/train/seqA_s0_f00000") is JobState.SUCCEEDED
        assert info.exists()  # not ours to remove
    finally:
        srv.close()


def _snapshot(rows: dict) -> dict:
    return {
        i: (r.state, r.frames_done, r.frames_expected, r.failure_class, r.exclude_reason)
        for i, r in rows.items()
    }


def test_tracker_incremental_refresh_matches_a_full_read(fx: Fixture) -> None:
    """The tracker's event-driven refresh sees exactly what a fresh full read sees."""
    from farm.operator.tracker import RunTracker

    led = fx.led
    tracker = RunTracker(led, RUN)
    first = tracker.refresh()
    assert set(first) == set(fx.ids.values())
    row = first[fx.ids["sim"]]
    assert (row.split, row.sequence, row.subject, row.start_frame, row.video) == (
        "train", "seqA", 0, 48, "seqA_s0_f00048",
    )  # fmt: skip
    # Changes of every kind: progress (no event), completion with a new follow-up job,
    # an exclusion, a re-queue, a re-exclusion with another reason (no event either).
    assert led.heartbeat(fx.ids["run"], fx.run_token, frames_done=30, frames_expected=40)
    follow = make_job(fx.run, "validation", "seqC", 0, 48, 90, 90, previous=fx.ids["run"])
    tok = _claim(led, fx.ids["wait"])
    assert led.complete(fx.ids["wait"], tok, {"frames_done": 40}, follow_up=follow)[0]
    led.exclude(fx.ids["done"], "cloth_failure", who="x")
    led.enqueue([fx.ids["bad"]], from_states=(JobState.FAILED,))
    led.exclude(fx.ids["excl"], "other", who="y")
    tracker.touch([fx.ids["excl"]])
    second = tracker.refresh()
    assert tracker._full_at and tracker._last_event  # the second one was incremental
    truth = RunTracker(led, RUN).refresh()
    assert _snapshot(second) == _snapshot(truth)
    assert second[fx.ids["run"]].frames_done == 30
    assert follow.job_id in second and second[fx.ids["excl"]].exclude_reason == "other"
    # Failures seen by the incremental refresh join the recent-failure list, once.
    before = [e.id for e in tracker.recent_failures(10)]
    tok = _claim(led, fx.ids["bad"])
    assert led.fail(fx.ids["bad"], tok, FailureClass.RENDER, "GPU fell over") is JobState.QUEUED
    tracker.refresh()
    newest = tracker.recent_failures(10)
    assert newest[0].job == fx.ids["bad"] and newest[0].fields["message"] == "GPU fell over"
    assert [e.id for e in newest[1:]] == before[:9]
    # A history trimmed past the last event read forces a full comparison.
    led.exclude(fx.ids["bad"], "gt_error", who="z")  # its event is then trimmed away
    led.r.xtrim(f"bg:run:{RUN}:events", maxlen=0)
    led.exclude(follow.job_id, "other", who="z")
    assert _snapshot(tracker.refresh()) == _snapshot(RunTracker(led, RUN).refresh())
