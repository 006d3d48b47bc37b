"""The farm end to end: real Redis servers, real ``farm worker`` processes (Celery
prefork workers), real Blender jobs with tiny settings (a few seconds each).

- a local run of the sample completes, follow-ups by the 48-frame rule included, and
  the output root holds exactly the videos the ledger says succeeded;
- submitting the same run again plans nothing new;
- SIGKILL of a worker's process group mid-job: another worker finishes it, once;
- a duplicate delivery of a running job renders nothing twice and promotes once;
- a Redis crash and restart (append-only file on) loses no job;
- a malformed sequence fails its job with a clear reason, every other job succeeds.
"""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import psutil
import pytest
from farm_testing import (
    FAST,
    blender_processes,
    kill_worker,
    small_run,
    solo_job,
    solo_run,
    stop_workers,
    submit,
    verify_checksums,
    wait_for,
    wait_rendering,
)

from farm.broker.celery_app import make_celery, publish_jobs
from farm.broker.connection import parse_redis_url
from farm.broker.embedded_redis import EmbeddedRedis
from farm.contract import MIN_RESTART_GAP
from farm.dataset.safe_pickle import load_restricted_pickle
from farm.local.run import LocalRunReport, LocalWorker, run_local, start_local_worker
from farm.sample import SampleInfo
from farm.scheduler.ledger import JobRecord, JobState, Ledger
from farm.scheduler.plan import RunSettings, next_start
from farm.scheduler.submit import submit_run
from farm.storage.layout import STAGING, read_manifest
from farm.storage.paths import attempt_dir_under

pytestmark = [pytest.mark.redis, pytest.mark.blender]

N_FRAMES = 60


def _records(led: Ledger, run: str) -> list[JobRecord]:
    return led.jobs(list(led.iter_jobs(run)))


def _videos_on_disk(out: Path) -> set[Path]:
    return {p.parent for p in out.glob("*/*/*/meta.json")}


def _assert_outputs_match_ledger(out: Path, recs: list[JobRecord]) -> None:
    succeeded = [r for r in recs if r.state is JobState.SUCCEEDED]
    assert _videos_on_disk(out) == {Path(r.output) for r in succeeded}
    for r in succeeded:
        video = Path(r.output)
        assert verify_checksums(video) == [], video
        m = read_manifest(video)
        frames = [f.frame for f in m.frames]
        assert frames == m.result.frames_written
        assert all((video / f.image).is_file() for f in m.frames)
        assert int(r.raw["frames_written"]) == len(frames) == r.frames_done
    staging = out / STAGING
    assert not staging.exists() or list(staging.iterdir()) == [], "staging leftovers"


# -- a local run of the sample ----------------------------------------------------------


@pytest.fixture(scope="module")
def local_run(
    sample60: SampleInfo, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[LocalRunReport, Ledger, RunSettings, Path]]:
    out = tmp_path_factory.mktemp("local-run") / "out"
    run = small_run("sample", sample60.dataset_root, sample60.smpl_dir, out, frame_limit=2)
    report = run_local(run, workers=2, settings=FAST, show_progress=False)
    # The run is over and its Redis shut down; start it again on the same files to
    # read what it persisted.
    srv = EmbeddedRedis(out / ".farm" / "redis").start()
    led = Ledger(srv.client(), FAST)
    yield report, led, run, out
    srv.close()


def test_a_local_run_of_the_sample_completes(local_run: tuple) -> None:
    report, led, run, out = local_run
    assert report.ok, [(j.id, j.failure_class, j.message) for j in report.failed]
    recs = _records(led, run.name)
    assert recs and all(r.state is JobState.SUCCEEDED for r in recs), [
        (r.id, r.state, r.message) for r in recs if r.state is not JobState.SUCCEEDED
    ]
    follow_ups = [r for r in recs if r.previous]
    assert follow_ups, "the sample must exercise the 48-frame follow-ups"
    assert report.summary.total == len(recs) == report.submit.planned + len(follow_ups)
    assert not (out / ".farm" / "redis.json").exists()  # removed when the run ended


def test_the_48_frame_rule_holds_between_consecutive_videos(local_run: tuple) -> None:
    _, led, run, _ = local_run
    recs = _records(led, run.name)
    by_id = {r.id: r for r in recs}
    tracks: dict[tuple[str, str, int], list[JobRecord]] = defaultdict(list)
    for r in recs:
        tracks[(r.split, r.sequence, r.subject)].append(r)
    checked = 0
    for track in tracks.values():
        track.sort(key=lambda r: r.start_frame)
        for r in track:
            assert r.stop_frame is not None or r.stop_reason == "end_of_sequence"
            expected = next_start(r.start_frame, r.stop_frame, r.segment_end)
            children = [c for c in track if c.previous == r.id]
            if expected is None:
                assert children == [] and r.follow_up is None
            else:
                assert [c.start_frame for c in children] == [expected]
                assert r.follow_up == children[0].id
                assert expected == max(r.stop_frame, r.start_frame + MIN_RESTART_GAP)  # type: ignore[type-var]
                assert children[0].segment_end == r.segment_end
        for a, b in zip(track, track[1:], strict=False):
            if a.segment_end == b.segment_end:  # the same stretch of valid camera poses
                assert b.start_frame >= a.start_frame + MIN_RESTART_GAP
                assert b.start_frame >= (a.stop_frame or 0)
                assert b.previous == a.id and by_id[b.previous] is a
                checked += 1
            else:  # a new stretch starts a fresh video at its first valid frame
                assert b.start_frame >= a.segment_end and b.previous is None
    assert checked >= 1


def test_the_output_root_holds_exactly_the_succeeded_videos(local_run: tuple) -> None:
    _, led, run, out = local_run
    recs = _records(led, run.name)
    _assert_outputs_match_ledger(out, recs)
    for r in recs:
        (attempt,) = led.attempts(r.id)
        assert attempt.outcome == "succeeded"
        m = read_manifest(Path(r.output))
        assert attempt.token in m.attempt  # written by its one attempt
        assert m.spec.seed == r.spec.seed and m.spec.run == "sample"
    work = run.work_root()
    assert not work.exists() or not any(p.is_file() for p in work.rglob("*")), "work dirs left"


def test_submitting_the_same_run_twice_plans_nothing_new(local_run: tuple) -> None:
    _, led, run, out = local_run
    before = led.summary(run.name)
    n_events = len(led.events(run.name, count=100_000))
    published: list[str] = []
    result = submit_run(led, run, published.extend)
    assert result.new_run is False and result.added == [] and published == []
    # The same through the command line, against the same (restarted) Redis.
    url = f"unix://{led.r.connection_pool.connection_kwargs['path']}"
    cmd = [
        sys.executable, "-c", "from farm.cli import app; app(prog_name='farm')", "submit",
        str(run.dataset_root), "--smpl", str(run.smpl_dir), "--out", str(out),
        "--redis", url, "--run", run.name, "--profile", "fast", "--frames", "2",
        "--grid", "16", "--settle", "6", "--settle-max", "6", "--scale", "0.25", "--samples", "8",
    ]  # fmt: skip
    # The CLI builds the same settings as small_run: check that first.
    from farm.cli.farm_commands import build_run_settings

    same = build_run_settings(
        name=run.name, dataset_root=run.dataset_root, smpl_dir=run.smpl_dir, output_root=out,
        profile="fast", frames=2, grid=16, settle=6, settle_max=6, scale=0.25, samples=8,
    )  # fmt: skip
    assert same.comparable() == run.comparable()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "0 new jobs queued" in proc.stdout and "already existed" in proc.stdout
    after = led.summary(run.name)
    assert after == before
    assert len(led.events(run.name, count=100_000)) == n_events
    # Other settings under the same name are refused, naming the way out.
    other = [*cmd]
    other[other.index("--frames") + 1] = "3"
    proc = subprocess.run(other, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 3 and "already exists with other settings" in proc.stderr


# -- workers dying and duplicates --------------------------------------------------------


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[EmbeddedRedis, Path]]:
    """A Redis server for the cluster-style tests (workers started by each test)."""
    base = tmp_path_factory.mktemp("cluster")
    srv = EmbeddedRedis(base / "redis").start()
    yield srv, base
    srv.close()


def _cluster_worker(cluster: tuple[EmbeddedRedis, Path], name: str) -> LocalWorker:
    """A ``farm worker`` named ``name`` on the cluster's Redis, logging under its folder."""
    srv, base = cluster
    return start_local_worker(srv.url, name, FAST, base / "logs")


def _submit_solo(
    cluster: tuple[EmbeddedRedis, Path], sample60: SampleInfo, name: str, **kw: object
) -> tuple[Path, RunSettings, Ledger, str]:
    """Submit a :func:`solo_run` named ``name`` to the cluster's Redis, into its own
    output root: that root, the run, its ledger and its first job."""
    srv, base = cluster
    out = base / f"{name}-out"
    run = solo_run(name, sample60, out, **kw)
    return out, run, submit(srv.url, run), solo_job(name)


def test_sigkill_of_a_worker_mid_job_another_worker_finishes_it(
    sample60: SampleInfo, cluster: tuple[EmbeddedRedis, Path]
) -> None:
    out, run, led, first = _submit_solo(cluster, sample60, "kill", frame_limit=16)
    a = _cluster_worker(cluster, "kill-a")
    b = None
    try:
        rec = wait_rendering(led, first, 120, a.log_path)
        assert rec.frames_done < 16, "the job must still be running when its worker is killed"  # type: ignore[union-attr]
        token_a = rec.token  # type: ignore[union-attr]
        assert blender_processes(token_a), "worker A's Blender process should be running"
        kill_worker(a)
        # Blender dies with its worker (parent-death signal): nothing renders for A.
        wait_for(lambda: not blender_processes(token_a), 20, "A's Blender process to die")
        b = _cluster_worker(cluster, "kill-b")
        done = wait_for(
            lambda: (r := led.job(first)) and r.state is JobState.SUCCEEDED and r,
            180,
            f"worker B to finish the job (log {b.log_path})",
        )
        wait_for(lambda: led.summary("kill").done, 180, "the follow-up job")
    finally:
        stop_workers(b, a)
    att = led.attempts(first)
    assert len(att) == 2
    assert (att[0].outcome, att[0].failure_class, att[0].infrastructure) == (
        "lost",
        "lost_worker",
        True,
    )
    assert att[0].worker.startswith("kill-a:") and att[0].token == token_a
    assert att[1].outcome == "succeeded" and att[1].worker.startswith("kill-b:")
    assert done.content_failures == 0 and done.infra_failures == 1  # type: ignore[union-attr]
    # The video is complete, written once (by attempt 2), with no staging leftovers.
    m = read_manifest(Path(done.output))  # type: ignore[union-attr]
    assert [f.frame for f in m.frames] == list(range(16))
    assert att[1].token in m.attempt
    succeeded_events = [e for e in led.job_events("kill", first) if e.type == "succeeded"]
    assert len(succeeded_events) == 1
    recs = _records(led, "kill")
    assert all(r.state is JobState.SUCCEEDED for r in recs) and len(recs) == 2
    _assert_outputs_match_ledger(out, recs)
    a_work = attempt_dir_under(
        run.work_root(), "train", "outdoors_solo_00_s0_f00000", att[0].n, token_a
    )
    assert not a_work.exists()


def test_a_duplicate_delivery_of_a_running_job_renders_nothing_twice(
    sample60: SampleInfo, cluster: tuple[EmbeddedRedis, Path]
) -> None:
    srv, base = cluster
    out = base / "dup-out"
    run = solo_run("dup", sample60, out, resolution_scale=0.25)
    a = _cluster_worker(cluster, "dup-a")
    b = _cluster_worker(cluster, "dup-b")
    job = solo_job("dup")
    try:
        led = submit(srv.url, run)
        rec = wait_for(
            lambda: (r := led.job(job)) and r.state is JobState.RUNNING and r,
            120,
            "a worker to claim the job",
            poll=0.05,
        )
        owner = rec.owner  # type: ignore[union-attr]
        # Celery delivers at least once: a second message for the running job.
        publish_jobs(make_celery(parse_redis_url(srv.url), FAST), [job], FAST.queue)
        wait_for(lambda: led.summary("dup").done, 180, "the run to finish")
    finally:
        stop_workers(a, b)
    att = led.attempts(job)
    assert len(att) == 1 and att[0].outcome == "succeeded" and att[0].worker == owner
    events = led.job_events("dup", job)
    assert [e.type for e in events].count("claimed") == 1
    assert [e.type for e in events].count("succeeded") == 1
    dropped = [e for e in events if e.type == "dropped"]
    assert len(dropped) == 1 and dropped[0].fields["reason"].startswith("owned")
    assert dropped[0].fields["worker"] != owner
    m = read_manifest(Path(led.job(job).output))  # type: ignore[union-attr]
    assert att[0].token in m.attempt
    logs = sorted((out / ".farm" / "logs" / "dup" / "train").glob("outdoors_solo_00_s0_f00000.*"))
    assert [p.name for p in logs] == ["outdoors_solo_00_s0_f00000.attempt1.log"]
    _assert_outputs_match_ledger(out, _records(led, "dup"))


def test_sigterm_hands_the_running_job_back_at_once(
    sample60: SampleInfo, cluster: tuple[EmbeddedRedis, Path]
) -> None:
    out, _, led, job = _submit_solo(cluster, sample60, "term", frame_limit=16)
    a = _cluster_worker(cluster, "term-a")
    b = None
    try:
        rec = wait_rendering(led, job, 120, a.log_path)
        token_a = rec.token  # type: ignore[union-attr]
        t0 = time.monotonic()
        os.kill(a.proc.pid, signal.SIGTERM)  # as systemd, Kubernetes or Slurm would
        wait_for(
            lambda: led.state(job) is JobState.QUEUED, 30, "the job to be handed back", poll=0.05
        )
        handed_back_s = time.monotonic() - t0
        assert handed_back_s < FAST.lease_s  # not by the reaper: the lease never expired
        assert a.proc.wait(timeout=60) == 0
        assert not blender_processes(token_a)
        assert not (out / STAGING).exists() or list((out / STAGING).iterdir()) == []
        b = _cluster_worker(cluster, "term-b")
        wait_for(lambda: led.summary("term").done, 180, "worker B to finish the run")
    finally:
        stop_workers(b, a)
    released, done = led.attempts(job)
    assert released.outcome == "released" and released.worker.startswith("term-a:")
    assert "SIGTERM" in released.message
    assert done.outcome == "succeeded" and done.worker.startswith("term-b:")
    rec = led.job(job)
    assert rec and rec.infra_failures == 0 and rec.content_failures == 0
    _assert_outputs_match_ledger(out, _records(led, "term"))
    assert led.workers() == [] or all(w.name != "term-a" for w in led.workers())


# -- a Redis restart ----------------------------------------------------------------------


def test_redis_restarted_during_a_run_loses_no_job(sample60: SampleInfo, tmp_path: Path) -> None:
    srv = EmbeddedRedis(tmp_path / "redis", appendfsync="everysec").start()
    out = tmp_path / "out"
    run = small_run("restart", sample60.dataset_root, sample60.smpl_dir, out, frame_limit=2)
    workers = []
    try:
        led = submit(srv.url, run)
        planned = led.summary("restart").total
        workers = [start_local_worker(srv.url, f"rs-{i}", FAST, tmp_path / "logs") for i in (1, 2)]
        wait_for(
            lambda: (
                led.counts("restart")["succeeded"] >= 1 and led.counts("restart")["running"] >= 1
            ),
            180,
            "one job done and one running",
            poll=0.1,
        )
        srv.kill()  # a crash: no SHUTDOWN, only what the append-only file holds survives
        time.sleep(1.0)
        srv.start()
        led = Ledger(srv.client(), FAST)
        assert led.summary("restart").total >= planned  # the ledger came back from the AOF
        wait_for(lambda: led.summary("restart").done, 300, "the run to finish after the restart")
        assert all(w.proc.poll() is None for w in workers), "the workers rode out the restart"
    finally:
        stop_workers(*workers)
        recs = _records(Ledger(srv.client(), FAST), "restart") if srv.running else []
        srv.close()
    assert recs and all(r.state is JobState.SUCCEEDED for r in recs), [
        (r.id, r.state, r.failure_class, r.message) for r in recs
    ]
    assert len({r.start_frame for r in recs if r.previous}) >= 1  # follow-ups survived too
    _assert_outputs_match_ledger(out, recs)


def test_an_interrupted_local_run_resumes_where_it_stopped(
    sample60: SampleInfo, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    cmd = [
        sys.executable, "-c", "from farm.cli import app; app(prog_name='farm')", "run",
        str(sample60.dataset_root), "--smpl", str(sample60.smpl_dir), "--out", str(out),
        "--run", "resume", "--profile", "fast", "--frames", "2", "--grid", "16", "--settle", "6",
        "--settle-max", "6", "--scale", "0.25", "--samples", "8",
    ]  # fmt: skip
    env = {**os.environ, **FAST.as_env()}
    first = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
    )
    try:
        wait_for(lambda: _videos_on_disk(out), 240, "a first video")
        info = (out / ".farm" / "redis.json").read_text()
        first.send_signal(signal.SIGINT)  # Ctrl-C
        text, _ = first.communicate(timeout=180)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 130, text
    assert "resume with the same command" in text
    # Workers stopped, Redis shut down cleanly, its address withdrawn.
    redis_pid = __import__("json").loads(info)["pid"]
    assert not psutil.pid_exists(redis_pid) or psutil.Process(redis_pid).status() == "zombie"
    assert not (out / ".farm" / "redis.json").exists()
    done_before = {p: p.stat().st_mtime_ns for p in _videos_on_disk(out)}
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=400, env=env)
    assert second.returncode == 0, second.stdout + second.stderr
    assert "(resumed)" in second.stdout and " 0 new" in second.stdout
    srv = EmbeddedRedis(out / ".farm" / "redis").start()
    try:
        led = Ledger(srv.client(), FAST)
        recs = _records(led, "resume")
        attempts = {r.output: led.attempts(r.id) for r in recs}
    finally:
        srv.close()
    assert recs and all(r.state is JobState.SUCCEEDED for r in recs)
    _assert_outputs_match_ledger(out, recs)
    for video, mtime in done_before.items():  # finished videos were not rendered again
        assert video.stat().st_mtime_ns == mtime
        assert [a.outcome for a in attempts[str(video)]] == ["succeeded"]


# -- a malformed sequence -------------------------------------------------------------


def _dataset_with_a_broken_sequence(sample60: SampleInfo, root: Path) -> Path:
    """A root with the sample's solo sequence and a copy of it whose poses are broken."""
    seqs = root / "sequenceFiles" / "train"
    seqs.mkdir(parents=True)
    (root / "imageFiles").mkdir()
    good = sample60.dataset_root / "sequenceFiles" / "train" / "outdoors_solo_00.pkl"
    (seqs / good.name).symlink_to(good)
    (root / "imageFiles" / "outdoors_solo_00").symlink_to(
        sample60.dataset_root / "imageFiles" / "outdoors_solo_00"
    )
    raw = load_restricted_pickle(good)
    raw["sequence"] = "broken_walk_00"
    raw["poses"] = [p[:, :70] for p in raw["poses"]]  # 70 instead of 72 values per frame
    with (seqs / "broken_walk_00.pkl").open("wb") as fh:
        pickle.dump(raw, fh, protocol=2)
    (root / "imageFiles" / "broken_walk_00").symlink_to(
        sample60.dataset_root / "imageFiles" / "outdoors_solo_00"
    )
    return root


@pytest.mark.smoke
def test_a_malformed_sequence_fails_its_job_and_the_rest_succeed(
    sample60: SampleInfo, tmp_path: Path
) -> None:
    root = _dataset_with_a_broken_sequence(sample60, tmp_path / "3DPW")
    out = tmp_path / "out"
    cmd = [
        sys.executable, "-c", "from farm.cli import app; app(prog_name='farm')", "run", str(root),
        "--smpl", str(sample60.smpl_dir), "--out", str(out), "--run", "bad", "--profile", "fast",
        "--frames", "1", "--grid", "16", "--settle", "6", "--settle-max", "6", "--scale", "0.25",
        "--samples", "8",
    ]  # fmt: skip
    env = {**os.environ, **FAST.as_env()}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=400, env=env)
    text = proc.stdout + proc.stderr
    assert proc.returncode == 1, text  # a failed job makes the run's exit status nonzero
    assert "broken_walk_00" in text and "poses" in text
    srv = EmbeddedRedis(out / ".farm" / "redis").start()
    try:
        led = Ledger(srv.client(), FAST)
        recs = {r.id: r for r in _records(led, "bad")}
    finally:
        srv.close()
    bad = recs.pop("bad/train/broken_walk_00_s0_f00000")
    assert bad.state is JobState.FAILED and bad.failure_class == "bad_input"
    assert "broken_walk_00.pkl" in bad.message and "'poses[0]'" in bad.message
    assert "Nx72" in bad.message and "60x70" in bad.message
    assert bad.attempts == 1 and bad.content_failures == 0  # failed at once, no retries
    assert recs and all(r.state is JobState.SUCCEEDED for r in recs.values())
    assert {r.sequence for r in recs.values()} == {"outdoors_solo_00"}
    _assert_outputs_match_ledger(out, list(recs.values()))
