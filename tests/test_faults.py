"""Faults that could lose work or stop a farm silently, each reproduced with
real parts: a redis-server, ``farm worker`` processes (Celery prefork workers), Blender
jobs with tiny settings, a real tmpfs for the full disk.

- two runs into one output root: the second is refused at submit; staging and work
  folders are scoped by run and attempt, so one run's clean-up never reaches another's;
  promotion refuses a folder that lacks a frame the render wrote;
- a full disk: the attempt fails as ``storage`` (not ``internal``, no content cap used),
  the worker pauses (``paused`` in the registry and ``farm status``) and the job is
  retried after a back-off once space is back, with no ``farm requeue``;
- a Redis outage longer than the lease: no render is taken from its owner;
- an acknowledgement that fails (the password changed mid-job): the worker's consumer
  is restarted and it works again;
- a render device that fails: the start-up probe refuses the worker; a device that fails
  after start quarantines the worker and hands its jobs back with their caps untouched.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import psutil
import pytest
from farm_testing import (
    FAST,
    SOLO,
    real_tmpfs,
    solo_job,
    solo_run,
    stop_workers,
    verify_checksums,
    wait_for,
    wait_rendering,
)

from farm.broker.celery_app import make_celery, publish_jobs
from farm.broker.connection import parse_redis_url
from farm.broker.embedded_redis import EmbeddedRedis
from farm.errors import StorageError
from farm.local.run import LocalWorker, start_local_worker
from farm.sample import SampleInfo
from farm.scheduler.ledger import JobState, Ledger, LedgerError
from farm.scheduler.plan import RunSettings
from farm.scheduler.submit import submit_run
from farm.settings import FarmSettings
from farm.storage.layout import (
    STAGING,
    IncompleteVideo,
    check_complete,
    read_manifest,
)
from farm.storage.roots import LocalRoot

pytestmark = [pytest.mark.redis]


def _connect(srv: EmbeddedRedis, settings: FarmSettings) -> tuple[Ledger, object]:
    target = parse_redis_url(srv.url)
    led = Ledger(target.client(), settings)
    app = make_celery(target, settings)
    return led, app


def _submit(led: Ledger, app: object, run: RunSettings, settings: FarmSettings) -> list[str]:
    res = submit_run(led, run, lambda ids: publish_jobs(app, ids, settings.queue))  # type: ignore[arg-type]
    return res.added


def _log(w: object) -> str:
    return Path(w.log_path).read_text(errors="replace")[-4000:]  # type: ignore[attr-defined]


# --- 1. two runs, one output root ---------------------------------------------------------


def test_a_second_run_writing_the_same_videos_into_one_output_root_is_refused(
    sample60: SampleInfo, redis_server: EmbeddedRedis, tmp_path: Path
) -> None:
    led, app = _connect(redis_server, FAST)
    out = tmp_path / "out"
    first = _submit(led, app, solo_run("first", sample60, out), FAST)
    assert first
    with pytest.raises(LedgerError) as err:
        _submit(led, app, solo_run("second", sample60, out), FAST)
    msg = str(err.value)
    assert "first" in msg and str(out) in msg and "--out" in msg and f"train/{SOLO}_s0" in msg
    assert "second" not in led.runs(), "a refused run leaves nothing in the ledger"
    # The same run again is a resubmission (idempotent), and another root is fine.
    assert _submit(led, app, solo_run("first", sample60, out), FAST) == []
    assert _submit(led, app, solo_run("second", sample60, tmp_path / "elsewhere"), FAST)


@pytest.mark.blender
def test_an_attempt_removes_only_its_own_jobs_leftovers_and_is_promoted_complete(
    sample60: SampleInfo, redis_server: EmbeddedRedis, tmp_path: Path
) -> None:
    """Leftovers of dead attempts of this job go; another run's folders for a video of
    the same name (beside it in the old, unscoped layout too) stay; and the promoted
    video has every frame its result lists, checksummed."""
    # The worker's registry entry names its Blender from the start-up probe, which
    # this test checks too.
    probed = FAST.model_copy(update={"device_probe": True})
    led, app = _connect(redis_server, probed)
    out = tmp_path / "out"
    run = solo_run("iso", sample60, out)
    video = f"{SOLO}_s0_f00000"
    other_old = out / STAGING / f"{video}.deadbeef"  # the layout before runs had folders
    other_new = out / STAGING / "other" / f"{video}.attempt1.deadbeef"
    dead_own = out / STAGING / "iso" / f"{video}.attempt0.cafe"
    other_work = out / ".farm" / "work" / "other" / "train" / video / "attempt1.deadbeef"
    for d in (other_old, other_new, dead_own, other_work):
        d.mkdir(parents=True)
        (d / "frame.jpg").write_bytes(b"somebody's frame")
    _submit(led, app, run, FAST)
    w = start_local_worker(redis_server.url, "iso-w", probed, tmp_path / "logs")
    try:
        rec = wait_for(
            lambda: (r := led.job(solo_job("iso"))) and r.terminal and r,
            300,
            f"the job to finish (log {w.log_path})",
        )
    finally:
        stop_workers(w)
    assert rec.state is JobState.SUCCEEDED, _log(w)  # type: ignore[union-attr]
    # The worker's health counters (the workers page and farm status --json show them).
    health = led.worker_fields("iso-w")
    assert (health["jobs_done"], health["jobs_failed"], health["frames_written"]) == (
        "1", "0", "6",
    ), health  # fmt: skip
    assert health["version_blender"].startswith("5.") and health["version_farm"], health
    assert (other_old / "frame.jpg").is_file() and (other_new / "frame.jpg").is_file()
    assert (other_work / "frame.jpg").is_file(), "another run's work dir was removed"
    assert not dead_own.exists(), "a dead attempt of this job should have been cleaned up"
    final = out / "train" / SOLO / video
    manifest = read_manifest(final)
    assert sorted(f.frame for f in manifest.frames) == sorted(manifest.result.frames_written)
    assert len(manifest.frames) == 6 and verify_checksums(final) == []
    assert not (out / STAGING / "iso").exists(), "the run's staging folder is removed once empty"

    # A copy of the promoted video with one frame deleted is refused, naming it, by both
    # the check and the promotion (nothing becomes visible).
    copy = tmp_path / "copy"
    subprocess.run(["cp", "-r", str(final), str(copy)], check=True)
    gone = manifest.frames[3].image
    (copy / gone).unlink()
    with pytest.raises(IncompleteVideo, match=gone):
        check_complete(copy, manifest.result.frames_written)
    assert isinstance(IncompleteVideo("x"), StorageError)  # retried, as infrastructure
    root = LocalRoot(tmp_path / "root2")
    from farm.storage.layout import VideoKey

    key = VideoKey("train", SOLO, video)
    with pytest.raises(IncompleteVideo):
        root.promote(copy, key, frames=manifest.result.frames_written)
    assert not root.occupied(key)
    # A manifest that does not list a frame the render says it wrote is refused too.
    with pytest.raises(IncompleteVideo, match="not in meta.json"):
        check_complete(final, [*manifest.result.frames_written, 999])


# --- 2. a full disk ------------------------------------------------------------------------


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A real 48 MiB tmpfs (the tests run as root, as CI does)."""
    with real_tmpfs(tmp_path / "disk", "48m") as mnt:
        yield mnt


def _fill(disk: Path) -> Path:
    """Fill the disk to the last byte with a ballast file (unbuffered writes)."""
    ballast = disk / "ballast"
    fd = os.open(ballast, os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        for size in (1 << 20, 4096, 1):
            with contextlib.suppress(OSError):
                while True:
                    os.write(fd, b"\0" * size)
    finally:
        os.close(fd)
    return ballast


@pytest.mark.blender
def test_a_full_disk_pauses_the_worker_and_the_job_is_retried_once_space_is_back(
    sample60: SampleInfo, redis_server: EmbeddedRedis, tmp_path: Path, small_disk: Path
) -> None:
    settings = FAST.model_copy(
        update={"retry_backoff_s": 1.0, "min_free_mb": 4.0, "disk_check_interval_s": 0.5}
    )
    led, app = _connect(redis_server, settings)
    out = small_disk / "out"  # the output root, its work dirs and logs: all on the tmpfs
    run = solo_run("disk", sample60, out, frame_limit=12)
    job = solo_job("disk")
    _submit(led, app, run, settings)
    w = start_local_worker(redis_server.url, "disk-w", settings, tmp_path / "logs")
    try:
        wait_rendering(led, job, 300, w.log_path)
        ballast = _fill(small_disk)
        paused = wait_for(
            lambda: next(
                (x for x in led.workers() if x.name == "disk-w" and x.fields.get("state")), None
            ),
            240,
            f"the worker to pause (log {w.log_path})",
        )
        rec = led.job(job)
        farm = str(Path(sys.executable).parent / "farm")
        status = subprocess.run(
            [farm, "status", "--redis", redis_server.url, "--run", "disk", "--json"],
            capture_output=True, text=True, check=False,
        )  # fmt: skip
        ballast.unlink()  # space is back
        done = wait_for(
            lambda: (r := led.job(job)) and r.state is JobState.SUCCEEDED and r,
            300,
            f"the retry to succeed (log {w.log_path})",
        )
        resumed = next(x for x in led.workers() if x.name == "disk-w")
    finally:
        stop_workers(w)
    assert paused.fields["state"] == "paused", paused.fields  # type: ignore[attr-defined]
    assert "free" in paused.fields["state_reason"], paused.fields  # type: ignore[attr-defined]
    assert rec is not None and rec.state is JobState.QUEUED, rec
    att = led.attempts(job)
    assert att[0].failure_class == "storage" and att[0].infrastructure, att[0]
    assert "No space left on device" in att[0].message or "free" in att[0].message, att[0]
    assert done.content_failures == 0, done  # type: ignore[union-attr]
    assert att[-1].outcome == "succeeded" and len(att) == 2, att
    assert done.failure_class is None, "the success clears the earlier failure"  # type: ignore[union-attr]
    assert not resumed.fields.get("state"), resumed.fields
    assert status.returncode == 0, status.stderr
    shown = json.loads(status.stdout)
    assert any(x["name"] == "disk-w" and x["state"] == "paused" for x in shown["workers"]), shown
    final = out / "train" / SOLO / f"{SOLO}_s0_f00000"
    assert verify_checksums(final) == [] and len(read_manifest(final).frames) == 12


# --- 3. a Redis outage longer than the lease -------------------------------------------------


@dataclass
class _Rendering:
    """A solo job rendering on a real worker beside its own Redis, for the outages."""

    srv: EmbeddedRedis
    led: Ledger
    job: str
    worker: LocalWorker
    blender: list[psutil.Process]  # this worker's Blender (not another test's, under xdist)


@contextlib.contextmanager
def _rendering(sample: SampleInfo, tmp_path: Path, name: str, frames: int) -> Iterator[_Rendering]:
    srv = EmbeddedRedis(tmp_path / "redis").start()
    led, app = _connect(srv, FAST)
    _submit(led, app, solo_run(name, sample, tmp_path / "out", frame_limit=frames), FAST)
    job = solo_job(name)
    w = start_local_worker(srv.url, f"{name}-w", FAST, tmp_path / "logs")
    try:
        wait_rendering(led, job, 300, w.log_path)
        blender = [p for p in psutil.Process(w.proc.pid).children(recursive=True)
                   if "blender_jobs" in p.cmdline()]  # fmt: skip
        yield _Rendering(srv, led, job, w, blender)
    finally:
        stop_workers(w)
        srv.close()


@pytest.mark.blender
def test_a_redis_outage_longer_than_the_lease_cancels_no_render(
    sample60: SampleInfo, tmp_path: Path
) -> None:
    with _rendering(sample60, tmp_path, "outage", 24) as it:
        led, job, w, blender = it.led, it.job, it.worker, it.blender
        it.srv.stop()
        time.sleep(FAST.lease_s * 2.5)  # well past every lease
        it.srv.start()
        # Another worker's reaper gets to the ledger first, before this worker's
        # heartbeat has reconnected: the lease has run out, but the owner is alive.
        reaped, _ = led.reap()
        held = led.reap_held_until
        done = wait_for(
            lambda: (r := led.job(job)) and r.terminal and r, 300, f"the job (log {w.log_path})"
        )
        att = led.attempts(job)
    log = _log(w)
    assert reaped == [] and held is not None, (reaped, held)
    assert done.state is JobState.SUCCEEDED, log  # type: ignore[union-attr]
    assert len(att) == 1 and att[0].outcome == "succeeded", att
    assert done.infra_failures == 0, done  # type: ignore[union-attr]
    assert blender and all(not p.is_running() for p in blender)
    assert "I/O operation on closed file" not in Path(w.log_path).read_text(errors="replace")


@pytest.mark.blender
def test_a_render_finished_during_a_long_outage_is_kept_and_recorded(
    sample60: SampleInfo, tmp_path: Path
) -> None:
    """Redis is down for over a minute (many leases), and the render finishes while it
    is: the worker keeps the finished video and records it when the ledger is back (one
    attempt, no content failure, nothing rendered twice). It used to give up after one
    lease and fail the job as ``internal``, which counts towards the attempt cap."""
    with _rendering(sample60, tmp_path, "longout", 4) as it:
        led, job, w = it.led, it.job, it.worker
        assert it.blender
        it.srv.stop()
        psutil.wait_procs(it.blender, timeout=300)  # the render ends while Redis is away
        # Past the client's own retries (about 35 s: farm.broker.connection) and many
        # leases (4 s), with the render finished and waiting to be recorded.
        time.sleep(70.0)
        it.srv.start()
        done = wait_for(
            lambda: (r := led.job(job)) and r.terminal and r, 300, f"the job (log {w.log_path})"
        )
        att = led.attempts(job)
        alive = w.proc.poll() is None
    log = _log(w)
    assert alive, log
    assert done.state is JobState.SUCCEEDED, log  # type: ignore[union-attr]
    assert len(att) == 1 and att[0].outcome == "succeeded", att
    assert done.content_failures == 0 and done.infra_failures == 0, done  # type: ignore[union-attr]
    final = tmp_path / "out" / "train" / SOLO / f"{SOLO}_s0_f00000"
    assert verify_checksums(final) == [] and len(read_manifest(final).frames) == 4
    # (Whether the client's own retries or the worker's patience rode the outage out
    # depends on when the render ended; what matters is the outcome above.)
    full = Path(w.log_path).read_text(errors="replace")  # _log keeps only the end
    # The heartbeat that was waiting out the outage when the job ended does not report
    # the finished job's lease as lost.
    assert "lost: cancelling the job" not in full, log


# --- 4. an acknowledgement that fails -------------------------------------------------------


@pytest.mark.blender
@pytest.mark.slow
def test_a_worker_whose_ack_failed_works_again(sample60: SampleInfo, tmp_path: Path) -> None:
    # A short patience with the unreachable ledger (a lease; the default waits an
    # hour), so that the job ends, and its ack fails, while the password is wrong.
    settings = FAST.model_copy(update={"consumer_stuck_s": 10.0, "record_patience_s": 4.0})
    srv = EmbeddedRedis(tmp_path / "redis", password="old-secret").start()
    led, app = _connect(srv, settings)
    # The job must end, and so its ack fail, while the password is wrong: the outage
    # below lasts until the worker's log shows the failed acknowledgement (its last
    # frames, then its patience with an unreachable ledger: a lease, then retries), so
    # a loaded machine makes it longer, never too short.
    first = solo_run("ack", sample60, tmp_path / "out", frame_limit=4)
    _submit(led, app, first, settings)
    job = solo_job("ack")
    w = start_local_worker(srv.url, "ack-w", settings, tmp_path / "logs")
    admin = srv.client()
    try:
        wait_rendering(led, job, 300, w.log_path)
        # No process of the worker carries the password on its command line (any user
        # can read /proc/PID/cmdline), and Blender does not even have it in its
        # environment.
        tree = [psutil.Process(w.proc.pid), *psutil.Process(w.proc.pid).children(recursive=True)]
        assert len(tree) >= 4, tree  # farm worker, celery, its pool child, blender
        for proc in tree:
            assert "old-secret" not in " ".join(proc.cmdline()), proc.cmdline()
        blender = [x for x in tree if "blender_jobs" in x.cmdline()]
        assert blender and all("old-secret" not in json.dumps(x.environ()) for x in blender), (
            "Blender was given the ledger's password"
        )
        # The password changes while the job renders, and every connection is dropped:
        # the worker's reconnects (its ack among them) fail until it is restored.
        admin.config_set("requirepass", "new-secret")
        admin.execute_command("CLIENT", "KILL", "TYPE", "normal", "SKIPME", "yes")
        wait_for(
            lambda: "Couldn't ack" in Path(w.log_path).read_text(errors="replace"),
            300,
            f"the acknowledgement to fail (log {w.log_path})",
            poll=0.5,
        )
        admin.config_set("requirepass", "old-secret")
        wait_for(lambda: (r := led.job(job)) and r.terminal, 300, f"the job (log {w.log_path})")
        # New work: the worker must take it.
        second = solo_run("ack2", sample60, tmp_path / "out2")
        _submit(led, app, second, settings)
        job2 = solo_job("ack2")
        wait_for(
            lambda: (r := led.job(job2)) and r.state is JobState.SUCCEEDED and r,
            240,
            f"the worker to take new work (log {w.log_path})",
        )
        att2 = led.attempts(job2)
        first_state = led.job(job).state  # type: ignore[union-attr]
        me = next(x for x in led.workers() if x.name == "ack-w")
    finally:
        stop_workers(w)
        srv.close()
    assert att2[-1].worker.startswith("ack-w:"), att2
    log = Path(w.log_path).read_text(errors="replace")
    restarted = int(me.fields.get("consumer_restarts", "0"))
    assert "Couldn't ack" in log, "the fault was not reproduced: no acknowledgement failed"
    # kombu's consumer never asks for another message after that: only the watch's
    # restart of the stuck consumer explains the second job.
    assert restarted >= 1 and "consumer is stuck" in log, log[-3000:]
    assert first_state is JobState.SUCCEEDED


# --- 5. a render device that fails ---------------------------------------------------------


@pytest.mark.blender
def test_a_worker_whose_device_fails_its_probe_exits_with_the_reason(
    redis_server: EmbeddedRedis, tmp_path: Path
) -> None:
    probed = FAST.model_copy(update={"device_probe": True})  # the probe is what is tested
    w = start_local_worker(redis_server.url, "nogpu", probed, tmp_path / "logs", device="cuda")
    rc = w.proc.wait(timeout=120)
    log = Path(w.log_path).read_text(errors="replace")
    assert rc == 2, log[-3000:]
    assert "failed its probe" in log and "CUDA" in log, log[-3000:]
    led = Ledger(redis_server.client(), FAST)
    assert not any(x.name == "nogpu" for x in led.workers()), "a refused worker never registers"


@pytest.mark.blender
def test_a_device_that_fails_after_start_quarantines_the_worker(
    sample60: SampleInfo,
    redis_server: EmbeddedRedis,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    settings = FAST.model_copy(update={"device_failures_to_quarantine": 2, "device_probe": True})
    fault = tmp_path / "gpu-fell-off-the-bus"
    monkeypatch.setenv("FARM_INJECT_DEVICE_FAULT", str(fault))
    led, app = _connect(redis_server, settings)
    w = start_local_worker(redis_server.url, "sick", settings, tmp_path / "logs")
    wait_for(lambda: any(x.name == "sick" for x in led.workers()), 120, "the probe to pass")
    fault.touch()  # the device fails from now on
    run = solo_run("sick", sample60, tmp_path / "out", sequences=(SOLO, "courtyard_pair_00"))
    ids = _submit(led, app, run, settings)
    healthy = None
    try:
        quarantined = wait_for(
            lambda: next(
                (x for x in led.workers()
                 if x.name == "sick" and x.fields.get("state") == "quarantined"), None
            ),
            240,
            f"the worker to quarantine itself (log {w.log_path})",
        )  # fmt: skip
        time.sleep(3)  # it takes nothing more
        attempts = {i: led.attempts(i) for i in ids}
        recs = led.jobs(ids)
        monkeypatch.delenv("FARM_INJECT_DEVICE_FAULT")
        healthy = start_local_worker(redis_server.url, "healthy", settings, tmp_path / "logs")
        wait_for(
            lambda: all(r.state is JobState.SUCCEEDED for r in led.jobs(ids)),
            400,
            f"the healthy worker to render them (log {healthy.log_path})",
        )
    finally:
        stop_workers(healthy, w)
    assert "device failures in a row" in quarantined.fields["state_reason"]  # type: ignore[attr-defined]
    tried = [a for per in attempts.values() for a in per]
    assert len(tried) == 2, tried  # two device failures, then nothing more
    assert all(a.outcome == "released" and "device" in a.message for a in tried), tried
    assert all(r.state is JobState.QUEUED for r in recs), recs
    assert all(r.content_failures == 0 and r.infra_failures == 0 for r in recs), recs


# --- the smaller faults and the pieces ------------------------------------------------------


def test_a_killed_worker_leaves_the_registry(redis_server: EmbeddedRedis) -> None:
    """A SIGKILLed worker never unregisters: the maintenance expires it."""
    from farm.scheduler.maintenance import Maintenance

    settings = FAST.model_copy(update={"worker_expire_s": 30.0})
    led = Ledger(redis_server.client(), settings)
    led.register_worker("gone", {"host": "h"})
    led.register_worker("alive", {"host": "h"})
    led.r.zadd(f"{led.p}:workers", {"gone": int((time.time() - 31) * 1000)})
    Maintenance(led, lambda ids: None, settings).tick()
    assert [w.name for w in led.workers()] == ["alive"]
    assert led.worker_fields("gone").get("expired_at"), "kept a while, marked expired"
    assert led.r.ttl(f"{led.p}:worker:gone") > 0


def test_retries_back_off_exponentially_with_jitter() -> None:
    import random

    from farm.scheduler.backoff import retry_backoff_s

    s = FarmSettings(retry_backoff_s=10.0, retry_backoff_max_s=100.0)
    rng = random.Random(1)
    for attempt, full in ((1, 10.0), (2, 20.0), (3, 40.0), (4, 80.0), (5, 100.0), (9, 100.0)):
        draws = [retry_backoff_s(s, attempt, rng) for _ in range(200)]
        assert all(full / 2 <= d <= full for d in draws), (attempt, min(draws), max(draws))
        assert max(draws) - min(draws) > full / 4, "jittered"
    assert retry_backoff_s(FarmSettings(retry_backoff_s=0), 3) == 0.0
