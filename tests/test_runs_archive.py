"""``farm runs`` and ``farm runs archive`` against a real redis-server, and the one
message of the commands that need ``--run`` when the ledger holds several runs."""

from __future__ import annotations

import json
import uuid
from pathlib import Path

import pytest
import redis
from typer.testing import CliRunner

from farm.broker.embedded_redis import EmbeddedRedis
from farm.cli import app
from farm.cli.exit_codes import ExitCode
from farm.scheduler.ledger import JobState, Ledger
from farm.scheduler.plan import Plan, RunSettings, make_job
from farm.scheduler.submit import submit_run
from farm.settings import FarmSettings

pytestmark = pytest.mark.redis


def farm(server: EmbeddedRedis, *args: str) -> tuple[int, str, str]:
    res = CliRunner().invoke(app, [*args, "--redis", server.url], env={"COLUMNS": "200"})
    return res.exit_code, res.stdout, res.stderr


def make_run(led: Ledger, name: str, out: Path, *, by: str = "") -> list[str]:
    """A run of three queued jobs, created as `farm submit` does (who is recorded)."""
    run = RunSettings(name=name, dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=out)
    jobs = [make_job(run, "train", "seqA", i, 0, 40, 40) for i in range(3)]
    led.create_run(run, who=by)
    led.add_jobs(jobs, enqueue=True)
    return [j.job_id for j in jobs]


def test_submit_records_who_submitted(r: redis.Redis, tmp_path: Path) -> None:
    led = Ledger(r, FarmSettings())
    run = RunSettings(
        name="sub", dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=tmp_path
    )
    submit_run(led, run, lambda ids: None, plan=Plan(run=run, jobs=[]), by="ana@desk")
    assert led.run_created_by("sub") == "ana@desk"


def test_runs_lists_each_run_with_counts_priority_pause_and_who(
    r: redis.Redis, server: EmbeddedRedis, tmp_path: Path
) -> None:
    led = Ledger(r, FarmSettings())
    ids = make_run(led, "alpha", tmp_path / "a", by="ana@desk")
    make_run(led, "beta", tmp_path / "b")
    tok = uuid.uuid4().hex
    assert led.claim(ids[0], "w1", tok).ok
    assert led.complete(ids[0], tok, {"frames_done": 40})[0]
    led.pause_run("beta", who="bo")

    code, out, err = farm(server, "runs", "--json")
    assert code == 0, err
    rows = {row["name"]: row for row in json.loads(out)["runs"]}
    assert rows["alpha"]["counts"] == {
        "queued": 2, "running": 0, "succeeded": 1, "failed": 0, "excluded": 0
    }  # fmt: skip
    assert rows["alpha"]["created_by"] == "ana@desk" and not rows["alpha"]["paused"]
    assert rows["beta"]["paused"] and rows["beta"]["paused_by"] == "bo"
    assert rows["beta"]["priority"] == "normal" and rows["beta"]["created_at"] > 0

    code, out, _ = farm(server, "runs")
    assert code == 0
    alpha = next(line for line in out.splitlines() if "alpha" in line)
    assert "ana@desk" in alpha and "normal" in alpha
    assert "yes (bo)" in next(line for line in out.splitlines() if "beta" in line)


def test_archive_moves_a_finished_run_out_of_the_way_and_records_who(
    r: redis.Redis, server: EmbeddedRedis, tmp_path: Path
) -> None:
    led = Ledger(r, FarmSettings())
    ids = make_run(led, "old", tmp_path / "old")
    make_run(led, "new", tmp_path / "new")
    for job_id in ids:
        tok = uuid.uuid4().hex
        assert led.claim(job_id, "w1", tok).ok
        assert led.complete(job_id, tok, {"frames_done": 40})[0]
    video = tmp_path / "old" / "train" / "video.mp4"
    video.parent.mkdir(parents=True)
    video.write_bytes(b"mp4")
    before = set(r.keys("bg:*old*"))

    code, out, err = farm(server, "runs", "archive", "old", "--by", "ana", "--yes", "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["by"] == "ana" and doc["jobs"] == 3 and doc["archived"] == 1
    assert led.runs() == ["new"]
    assert led.job(ids[0]) is None and led.get_run("old") is None
    assert not r.exists("bg:run:old", "bg:run:old:jobs", "bg:ctl:priority:old")
    moved = set(r.keys("bg:ctl:archived:old:1:*"))
    assert len(moved) == doc["keys"] == len(before)
    assert f"bg:ctl:archived:old:1:job:{ids[0]}:attempts" in moved
    assert r.hget("bg:ctl:archive:old", "by") == "ana"
    assert video.read_bytes() == b"mp4"  # the videos stay
    # status and the other commands see one run now: no --run needed
    code, _, err = farm(server, "status", "--json")
    assert code == 0, err
    # the name can be used again; a second archive goes under its own number
    make_run(led, "old", tmp_path / "old")
    led.pause_run("old")
    assert led.archive_run("old", who="bo").n == 2
    assert [a.by for a in led.run_archives("old")] == ["ana", "bo"]


def test_archive_is_refused_while_a_job_runs_or_jobs_wait_in_an_unpaused_run(
    r: redis.Redis, server: EmbeddedRedis, tmp_path: Path
) -> None:
    led = Ledger(r, FarmSettings())
    ids = make_run(led, "busy", tmp_path)
    code, _, err = farm(server, "runs", "archive", "busy", "--yes")
    assert code == ExitCode.CONFLICT and "not paused" in err
    led.pause_run("busy")
    r.zadd("bg:run:busy:st:running", {ids[1]: 1})  # as if claimed before the pause
    code, _, err = farm(server, "runs", "archive", "busy", "--yes")
    assert code == ExitCode.CONFLICT and "running" in err
    r.zrem("bg:run:busy:st:running", ids[1])
    assert led.runs() == ["busy"]
    # paused, nothing running: archived, and asked first without --yes
    res = CliRunner().invoke(app, ["runs", "archive", "busy", "--redis", server.url], input="n\n")
    assert res.exit_code == ExitCode.FAILED and led.runs() == ["busy"]
    code, _, err = farm(server, "runs", "archive", "busy", "--yes")
    assert code == 0, err
    assert led.runs() == [] and led.job(ids[0]) is None
    assert not r.zscore("bg:retries", ids[0]) and led.counts("busy")[JobState.QUEUED] == 0
    code, _, err = farm(server, "runs", "archive", "nothere", "--yes")
    assert code == ExitCode.USAGE and "no run 'nothere'" in err


@pytest.mark.parametrize(
    "args",
    [("pause",), ("resume",), ("priority", "high"), ("status",), ("logs", "VIDEO")],
)
def test_a_command_that_needs_run_says_so_the_same_way(
    r: redis.Redis, server: EmbeddedRedis, tmp_path: Path, args: tuple[str, ...]
) -> None:
    led = Ledger(r, FarmSettings())
    video = make_run(led, "one", tmp_path / "1")[0].rsplit("/", 1)[1]
    make_run(led, "two", tmp_path / "2")
    code, _, err = farm(server, *(video if a == "VIDEO" else a for a in args))
    assert code != 0
    assert "give --run NAME (runs: one, two)" in " ".join(err.split()), err
