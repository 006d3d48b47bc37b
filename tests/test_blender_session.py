"""A Blender session (``farm worker --blender-session``) with real Blender, no mocks.

One cloth track of the sample (``farm job --stage simulate``, tiny settings) is
rendered as variants 0 and 1 by fresh processes (``farm job --stage render``) and
then through one :class:`~farm.worker.blender_session.BlenderSession`:

- the session's two jobs run in one Blender process and give the fresh processes'
  renders, composites and masks, pixel for pixel, and the same results; the second
  job's log holds its own output only, and says its ``bpy.data`` was empty;
- a job with a bad input (a truncated track) fails as a fresh process fails it, and
  the next job runs in the same process; a session retires after ``max_jobs``;
- a session killed between jobs is replaced and the next job succeeds;
- a cancel during a session job kills it, and the job ends ``killed`` as
  :func:`~farm.worker.execute.run_blender`'s does; the next job gets a new session;
- the serve mode's check: what a reset leaves (a persistent handler) is seen, a mesh
  is not left;
- a split run whose render worker keeps a session renders both variants in one
  Blender process.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from farm_testing import FAST, small_run, stop_workers, wait_for
from typer.testing import CliRunner

from farm.cli import app
from farm.compositing import FRAME_NAME, MASK_DIR, MASK_NAME
from farm.contract import (
    EXIT_SESSION_UNCLEAN,
    JOB_END_PREFIX,
    JOB_START_PREFIX,
    RENDER_PATTERN,
    FailureClass,
    JobResult,
    JobSpec,
    JobStage,
)
from farm.storage.layout import read_manifest
from farm.worker.blender_call import BlenderCall
from farm.worker.blender_session import BlenderSession
from farm.worker.execute import execute_job
from farm.worker.supervise import run_blender

pytestmark = pytest.mark.blender

PAIR = "courtyard_pair_00"
SPLIT = "test"
FRAMES = 2
NAME = f"{PAIR}_s0_f00000"
#: Seconds-long jobs on a CPU: a tiny cloth, 4 samples at a quarter of the size.
CONFIG = """\
[cloth]
grid = 8
settle_frames = 2
settle_max_frames = 2
quality_steps = 3
collision_steps = 2

[render]
name = "fast"
max_samples = 4
denoise = false
resolution_scale = 0.25
"""


def _job(sample_root, out: Path, *extra: str) -> None:
    config = out.parent / "tiny.toml"
    config.write_text(CONFIG)
    args = [
        "job", str(sample_root.dataset_root), "--smpl", str(sample_root.smpl_dir),
        "--sequence", PAIR, "--subject", "0", "--start", "0", "--out", str(out),
        "--frames", str(FRAMES), "--config", str(config), *extra,
    ]  # fmt: skip
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output


def _work_dir(out: Path, name: str) -> Path:
    (d,) = [p for p in (out / ".work").iterdir() if p.name.rsplit(".", 1)[0] == name]
    return d


class Fresh:
    """What the fresh processes made of the track: each variant's spec, work dir and
    promoted video."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.track = out / ".farm" / "tracks" / "local" / SPLIT / f"{NAME}.npz"

    def work(self, variant: int) -> Path:
        return _work_dir(self.out, NAME if variant == 0 else f"{NAME}_v{variant}")

    def spec(self, variant: int, output_dir: Path) -> JobSpec:
        spec = JobSpec.model_validate_json((self.work(variant) / "job.json").read_text())
        assert spec.stage is JobStage.RENDER
        return spec.model_copy(update={"output_dir": output_dir})

    def result(self, variant: int) -> JobResult:
        return JobResult.model_validate_json((self.work(variant) / "result.json").read_text())

    def promoted(self, variant: int) -> JobResult:
        """The promoted video's result (its ``meta.json``: with the ground-truth check)."""
        return read_manifest(self.video(variant)).result

    def video(self, variant: int) -> Path:
        return self.out / SPLIT / PAIR / (NAME if variant == 0 else f"{NAME}_v{variant}")


@pytest.fixture(scope="module")
def fresh(sample_root, tmp_path_factory: pytest.TempPathFactory) -> Fresh:
    """The track, and variants 0 and 1 rendered from it by ``farm job`` (fresh processes)."""
    out = tmp_path_factory.mktemp("fresh") / "out"
    _job(sample_root, out, "--stage", "simulate")
    for variant in (0, 1):
        _job(sample_root, out, "--stage", "render", "--variant", str(variant))
    return Fresh(out)


@pytest.fixture
def session() -> Iterator[BlenderSession]:
    s = BlenderSession()
    yield s
    s.close()


def _same_image(a: Path, b: Path) -> None:
    x, y = cv2.imread(str(a), cv2.IMREAD_UNCHANGED), cv2.imread(str(b), cv2.IMREAD_UNCHANGED)
    assert x is not None and y is not None, (a, b)
    assert x.shape == y.shape and np.array_equal(x, y), f"{b} differs from {a}"


def _starts(log: str) -> list[dict]:
    return [
        json.loads(line[len(JOB_START_PREFIX) :])
        for line in log.splitlines()
        if line.startswith(JOB_START_PREFIX)
    ]


def _comparable(r: JobResult) -> dict:
    """A result less what differs between any two runs of a job: its times, and its
    spec's digest (which covers the spec's work dir)."""
    return r.model_dump(
        exclude={"timings", "per_frame_simulate_s", "per_frame_render_s", "spec_digest"}
    )


def test_two_variants_in_one_session_are_the_fresh_processes_renders(
    fresh: Fresh, session: BlenderSession, tmp_path: Path
) -> None:
    pids = []
    for variant in (0, 1):
        work = tmp_path / f"v{variant}"
        staging = tmp_path / f"staging-v{variant}"
        log_path = tmp_path / f"v{variant}.log"
        r = execute_job(
            fresh.spec(variant, work), staging, BlenderCall(log_path=log_path), session=session
        )
        assert r.ok, r.message
        pids.append(session.pid)
        assert len(r.frames_written) == FRAMES
        # The same result, field for field, less its timings.
        assert _comparable(r) == _comparable(fresh.promoted(variant))
        for frame in r.frames_written:
            _same_image(fresh.work(variant) / RENDER_PATTERN.format(frame=frame),
                        work / RENDER_PATTERN.format(frame=frame))  # fmt: skip
            _same_image(fresh.video(variant) / MASK_DIR / MASK_NAME.format(frame=frame),
                        staging / MASK_DIR / MASK_NAME.format(frame=frame))  # fmt: skip
            a = cv2.imread(str(fresh.video(variant) / FRAME_NAME.format(frame=frame)))
            b = cv2.imread(str(staging / FRAME_NAME.format(frame=frame)))
            assert np.array_equal(a, b), f"composite {frame} of variant {variant}"
        log = log_path.read_text()
        (start,) = _starts(log)  # one job's start line: its own, nobody else's
        assert start["job"] == variant + 1 and start["pid"] == pids[-1]
        assert start["path"] == str(work / "job.json")
        assert set(start["data"].values()) == {0}, start["data"]  # bpy.data empty at start
        assert f"session {pids[-1]}, job {variant + 1}: bpy.data after the reset: 0 objects" in log
        assert log.count('"stage":"prepared"') == 1
        other = tmp_path / f"v{1 - variant}"
        assert str(other) not in log  # nothing of the other job
    assert pids[0] == pids[1] is not None and session.started == 1
    v0_log = (tmp_path / "v0.log").read_text()
    assert "BLANKETGEN_JOB_END" in v0_log and str(tmp_path / "v1") not in v0_log


def test_a_bad_job_leaves_the_session_working_and_a_session_retires(
    fresh: Fresh, tmp_path: Path
) -> None:
    bad_track = tmp_path / "cut.npz"
    bad_track.write_bytes(fresh.track.read_bytes()[:300])
    session = BlenderSession(max_jobs=2)
    try:
        bad = fresh.spec(0, tmp_path / "bad").model_copy(update={"cloth_track": bad_track})
        r = session.run(bad, BlenderCall(log_path=tmp_path / "bad.log"))
        pid = session.pid
        # As a fresh process fails it: bad input, the same message.
        alone = run_blender(bad.model_copy(update={"output_dir": tmp_path / "bad-fresh"}))
        assert r.failure_class is alone.failure_class is FailureClass.BAD_INPUT
        assert r.message == alone.message and "cut.npz" in r.message
        good = session.run(
            fresh.spec(0, tmp_path / "good"), BlenderCall(log_path=tmp_path / "good.log")
        )
        assert good.ok, good.message
        assert _comparable(good) == _comparable(fresh.result(0))
        assert _starts((tmp_path / "good.log").read_text())[0]["pid"] == pid
        # Two jobs: the session retired; the third job starts a new one.
        assert session.pid is None
        third = session.run(fresh.spec(1, tmp_path / "third"))
        assert third.ok and session.pid not in (None, pid) and session.started == 2
    finally:
        session.close()


def test_a_session_killed_between_jobs_is_replaced(
    fresh: Fresh, session: BlenderSession, tmp_path: Path
) -> None:
    assert session.run(fresh.spec(0, tmp_path / "a")).ok
    pid = session.pid
    assert pid is not None
    os.killpg(pid, signal.SIGKILL)
    wait_for(lambda: session.pid is None, 10, "the session to die")
    r = session.run(fresh.spec(1, tmp_path / "b"), BlenderCall(log_path=tmp_path / "b.log"))
    assert r.ok, r.message
    assert _comparable(r) == _comparable(fresh.result(1))
    assert session.pid not in (None, pid) and session.started == 2
    log = (tmp_path / "b.log").read_text()
    assert f"session {pid} died between jobs" in log
    assert _starts(log)[0]["job"] == 1  # a new session's first job


def test_cancel_kills_a_session_job_as_it_kills_a_fresh_process(
    fresh: Fresh, session: BlenderSession, tmp_path: Path
) -> None:
    assert session.run(fresh.spec(0, tmp_path / "warm")).ok  # a session job, not its first
    pid = session.pid
    results = {}
    for how in ("session", "fresh"):
        cancel = threading.Event()

        def on_progress(event: dict, cancel: threading.Event = cancel) -> None:
            if event.get("stage") == "prepared":
                cancel.set()

        spec = fresh.spec(1, tmp_path / how)
        run = session.run if how == "session" else run_blender
        t0 = time.monotonic()
        results[how] = run(spec, BlenderCall(on_progress=on_progress, cancel=cancel))
        assert time.monotonic() - t0 < 60
    for r in results.values():
        assert r.failure_class is FailureClass.KILLED and r.message == "cancelled and killed"
    assert not _alive(pid) and session.pid is None
    assert session.run(fresh.spec(1, tmp_path / "after")).ok
    assert session.pid not in (None, pid)


def _alive(pid: int | None) -> bool:
    if pid is None:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}").exists() and "Z" not in _state(pid)


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "Z"


CHECK = """
import bpy
from bpy.app.handlers import persistent
from blender_jobs.session import _reset_blender, blender_state, leftovers
at_import = blender_state()
baseline = _reset_blender(at_import)
assert leftovers(_reset_blender(at_import), baseline) == []  # a reset is a reset
bpy.data.meshes.new("left over")
bpy.data.materials.new("left over")
assert leftovers(blender_state(), baseline) == [
    "data materials: 1 (fresh: 0)", "data meshes: 1 (fresh: 0)"]
assert leftovers(_reset_blender(at_import), baseline) == []  # data blocks go
@persistent
def stays(*args):
    pass
bpy.app.handlers.load_post.append(stays)
print(leftovers(_reset_blender(at_import), baseline))  # a persistent handler stays
"""


#: A session whose first job finds a persistent handler an earlier job would have left
#: (registered as the job's path is read): it must refuse the job, not run it.
REFUSE = """
import sys
import bpy
from bpy.app.handlers import persistent
from blender_jobs.session import serve
@persistent
def left_by_an_earlier_job(*args):
    pass
class Lines:
    n = 0
    def readline(self):
        self.n += 1
        if self.n > 1:
            return ""
        bpy.app.handlers.load_post.append(left_by_an_earlier_job)
        return sys.argv[1] + "\\n"
sys.exit(serve(Lines()))
"""


def test_the_session_check_sees_what_a_reset_leaves(tmp_path: Path) -> None:
    res = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines()[-1] == (
        "['handlers load_post __main__.stays: 1 (fresh: 0)']"
    )
    job = tmp_path / "job.json"  # never read: the job is refused first
    res = subprocess.run(
        [sys.executable, "-c", REFUSE, str(job)], capture_output=True, text=True, timeout=120
    )
    assert res.returncode == EXIT_SESSION_UNCLEAN, res.stderr
    assert "refuses job 1" in res.stderr and "left_by_an_earlier_job: 1 (fresh: 0)" in res.stderr
    (end,) = [line for line in res.stdout.splitlines() if line.startswith(JOB_END_PREFIX)]
    assert json.loads(end[len(JOB_END_PREFIX) :]) == {
        "job": 1, "path": str(job), "rc": EXIT_SESSION_UNCLEAN
    }  # fmt: skip
    assert JOB_START_PREFIX not in res.stdout and not (tmp_path / "result.json").exists()


@pytest.mark.redis
def test_a_render_worker_with_a_session_renders_both_variants_in_one_blender(
    sample_root, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from farm.broker.embedded_redis import EmbeddedRedis
    from farm.local.run import start_local_worker
    from farm.scheduler.connection import connect
    from farm.scheduler.ledger import JobState
    from farm.scheduler.submit import submit_run

    solo, run_name = "outdoors_solo_00", "bs"
    v0 = f"{run_name}/train/{solo}_s0_f00000"
    ids = [f"{v0}.sim", v0, f"{v0}_v1"]
    srv = EmbeddedRedis(tmp_path / "redis").start()
    conn = connect(srv.url, settings=FAST)
    logs = tmp_path / "logs"
    workers = []
    try:
        run = small_run(
            run_name, sample_root.dataset_root, sample_root.smpl_dir, tmp_path / "out",
            frame_limit=2, sequences=(solo,), grid=8, settle_frames=2, quality_steps=3,
            collision_steps=2, max_samples=4, denoise=False, variants=2,
        )  # fmt: skip
        submit_run(conn.ledger, run, conn.publisher)
        workers.append(start_local_worker(srv.url, "sim-w", FAST, logs, stages="simulate"))
        monkeypatch.setenv("FARM_BLENDER_SESSION", "1")  # farm worker --blender-session
        workers.append(start_local_worker(srv.url, "render-w", FAST, logs, stages="render"))
        wait_for(
            lambda: all(conn.ledger.state(i) is JobState.SUCCEEDED for i in ids),
            600,
            f"the split run (logs in {logs})",
        )
        pids = []
        for job_id in ids[1:]:
            rec = conn.ledger.job(job_id)
            assert rec is not None and rec.raw.get("log"), job_id
            (start,) = _starts(Path(rec.raw["log"]).read_text())
            assert set(start["data"].values()) == {0}
            pids.append(start["pid"])
        assert pids[0] == pids[1], f"the two renders ran in Blender processes {pids}"
        registry = {w.name: w.fields for w in conn.ledger.workers()}
        assert registry["render-w"]["blender_session"] == "1"
        assert registry["sim-w"]["blender_session"] == "0"
        # The simulation got a process of its own, never a session.
        sim = conn.ledger.job(ids[0])
        assert sim is not None and not _starts(Path(sim.raw["log"]).read_text())
    finally:
        stop_workers(*workers)
        conn.close()
        srv.close()
