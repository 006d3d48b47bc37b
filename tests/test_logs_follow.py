"""``farm logs --follow`` (the running attempt's log as it grows, ending with the
attempt) and ``farm logs --worker`` (a worker's own log), against a real redis-server."""

from __future__ import annotations

import os
import queue
import subprocess
import threading
import uuid
from pathlib import Path

import pytest
import redis
from farm_testing import FARM
from typer.testing import CliRunner

from farm.broker.embedded_redis import EmbeddedRedis
from farm.cli import app
from farm.cli.exit_codes import ExitCode
from farm.operator.logs import follow, worker_log_path
from farm.scheduler.ledger import Ledger
from farm.scheduler.plan import PlannedJob, RunSettings, make_job
from farm.settings import FarmSettings
from farm.storage.paths import attempt_log_path, local_workers_log_dir

pytestmark = pytest.mark.redis

ROOT = Path(__file__).resolve().parents[1]


def test_follow_reads_the_end_then_each_new_line_and_ends_with_the_attempt(
    tmp_path: Path,
) -> None:
    log = tmp_path / "a.log"
    log.write_text("".join(f"old {i}\n" for i in range(10)) + "half")
    writes = iter(["-line\nnew 1\n", "new 2\nunended", None])
    polls: list[int] = []

    def sleep(_s: float) -> None:
        data = next(writes)
        polls.append(1)
        if data is not None:
            with log.open("a") as fh:
                fh.write(data)

    got = list(follow(log, lambda: len(polls) < 3, lines=3, sleep=sleep))
    assert got == ["old 7", "old 8", "old 9", "half-line", "new 1", "new 2", "unended"]


def test_follow_waits_for_a_log_that_is_not_there_yet(tmp_path: Path) -> None:
    log = tmp_path / "late.log"
    polls: list[int] = []

    def sleep(_s: float) -> None:
        polls.append(1)
        if len(polls) == 2:
            log.write_text("".join(f"l{i}\n" for i in range(5)))

    got = list(follow(log, lambda: len(polls) < 4, lines=1, sleep=sleep))
    assert got == [f"l{i}" for i in range(5)]  # read from its start once it appears


def _lines_of(proc: subprocess.Popen[str]) -> queue.Queue[str | None]:
    q: queue.Queue[str | None] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            q.put(line.rstrip("\n"))
        q.put(None)

    threading.Thread(target=pump, daemon=True).start()
    return q


def _until(q: queue.Queue[str | None], text: str, timeout: float = 60.0) -> list[str]:
    seen: list[str] = []
    while True:
        line = q.get(timeout=timeout)
        if line is None:
            raise AssertionError(f"ended before {text!r}: {seen}")
        seen.append(line)
        if text in line:
            return seen


def _running_job_with_log(
    r: redis.Redis, out: Path, name: str, text: str
) -> tuple[Ledger, PlannedJob, str, Path]:
    """A run ``name`` with one job claimed by a worker, its first attempt's log holding
    ``text``: the ledger, the job, the attempt's token and the log."""
    led = Ledger(r, FarmSettings())
    run = RunSettings(name=name, dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=out)
    job = make_job(run, "train", "seqA", 0, 0, 40, 40)
    led.create_run(run)
    led.add_jobs([job], enqueue=True)
    tok = uuid.uuid4().hex
    assert led.claim(job.job_id, "w1", tok).ok
    log = attempt_log_path(out, name, "train", job.video, 1)
    log.parent.mkdir(parents=True)
    log.write_text(text)
    return led, job, tok, log


def test_logs_follow_shows_new_lines_and_ends_when_the_attempt_ends(
    r: redis.Redis, server: EmbeddedRedis, tmp_path: Path
) -> None:
    led, job, tok, log = _running_job_with_log(
        r, tmp_path, "fol", "Blender 4.2 starting\nframe 1\n"
    )

    proc = subprocess.Popen(
        [*FARM, "logs", job.job_id, "--follow", "--redis", server.url],
        cwd=ROOT,
        env={**os.environ, "COLUMNS": "200"},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        q = _lines_of(proc)
        head = _until(q, "frame 1")
        assert "following" in head[0] and "attempt 1" in head[0]
        with log.open("a") as fh:
            fh.write("frame 2\n")
            fh.flush()
            _until(q, "frame 2")
            fh.write("frame 3\n")
        _until(q, "frame 3")
        assert proc.poll() is None  # still following while the attempt runs
        assert led.complete(job.job_id, tok, {"frames_done": 40})[0]
        tail = _until(q, "ended")
        assert "succeeded" in tail[-1]
        assert proc.wait(timeout=30) == 0, proc.stderr.read() if proc.stderr else ""
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_logs_follow_of_a_finished_attempt_prints_its_end_and_returns(
    r: redis.Redis, server: EmbeddedRedis, tmp_path: Path
) -> None:
    led, job, tok, log = _running_job_with_log(r, tmp_path, "fin", "done here\n")
    assert led.complete(job.job_id, tok, {"frames_done": 40})[0]
    res = CliRunner().invoke(app, ["logs", job.job_id, "-f", "--redis", server.url])
    assert res.exit_code == 0, res.stderr
    assert "it has ended" in res.stdout and "done here" in res.stdout


def test_logs_worker_prints_the_log_the_worker_recorded(
    r: redis.Redis, server: EmbeddedRedis, tmp_path: Path
) -> None:
    led = Ledger(r, FarmSettings())
    wlog = tmp_path / "w1.log"
    wlog.write_text("worker w1 up\nclaimed a job\n")
    led.register_worker("w1", {"host": "h", "log": str(wlog)})
    res = CliRunner().invoke(app, ["logs", "--worker", "w1", "--redis", server.url])
    assert res.exit_code == 0, res.stderr
    assert "claimed a job" in res.stdout and str(wlog) in res.stdout
    res = CliRunner().invoke(app, ["logs", "--worker", "nobody", "--redis", server.url])
    assert res.exit_code == ExitCode.USAGE and "not registered" in res.stderr
    res = CliRunner().invoke(app, ["logs", "--redis", server.url])
    assert res.exit_code == ExitCode.USAGE and "--worker" in res.stderr


def test_a_local_runs_worker_log_is_found_under_its_output_root(tmp_path: Path) -> None:
    folder = local_workers_log_dir(tmp_path)
    folder.mkdir(parents=True)
    (folder / "local-0.log").write_text("hi\n")
    assert worker_log_path("local-0", None, tmp_path) == folder / "local-0.log"
    assert worker_log_path("local-1", None, tmp_path) is None
