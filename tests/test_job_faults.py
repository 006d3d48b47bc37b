"""Faults around one job: how a death, a disk or a bad image is classed.

- A Blender process killed by SIGKILL is ``out_of_memory`` only with evidence (the
  cgroup's OOM counter went up), otherwise ``killed``: checked on fake cgroup trees
  (v2, v1, none) and with a real job process killed by the test.
- Local disk errors are ``storage`` (infrastructure, not counted), never ``internal``:
  a log, a work dir, ``inputs.npz`` and ``result.json`` on a real, full 64 KiB tmpfs.
  These tests mount one and so need root, as the CI and the dev containers run; they
  fail (not skip) without it, so a fault path never goes untested unnoticed.
- A bad source image (missing, or bytes that do not decode) of a frame the job renders
  fails it as ``bad_input`` before ``bpy`` is even imported; one of another frame
  does not concern it.
- ``farm job`` exits non-zero when no video was made.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator
from pathlib import Path

import pytest
from farm_testing import job_pids

from farm.cli.job_commands import job_exit_code
from farm.contract import (
    RENDER_PATTERN,
    RESULT_FILE,
    RESULT_LINE_PREFIX,
    SPEC_FILE,
    ClothSettings,
    FailureClass,
    JobResult,
    JobSpec,
    RenderProfile,
    SceneSettings,
    StageTimings,
    StopReason,
)
from farm.scene.job_inputs import INPUTS_FILE, prepare_job_inputs
from farm.worker.blender_call import BlenderCall, ProgressCallback
from farm.worker.cgroup_oom import OomCounter, cgroup_oom_counter, signal_death_class
from farm.worker.job_output import JobLog, JobOutput
from farm.worker.supervise import run_blender

PAIR = "courtyard_pair_00"  # two subjects; subject 0 has campose_valid false at 17..22
#: Seconds-long jobs on a CPU: the fast profile at a tenth of the size, a 4 x 4 cloth.
TINY_PROFILE = RenderProfile.named("fast").model_copy(
    update={"max_samples": 2, "resolution_scale": 0.1, "denoise": False}
)
TINY_CLOTH = ClothSettings(
    grid=4, settle_frames=1, settle_max_frames=1, quality_steps=2, collision_steps=1
)


def make_spec(sample, work: Path, **kw: object) -> JobSpec:
    """A job of the sample's two-subject sequence with tiny settings, working in ``work``."""
    fields: dict[str, object] = {
        "dataset_root": sample.dataset_root,
        "smpl_dir": sample.smpl_dir,
        "split": sample.sequence(PAIR).split,
        "sequence": PAIR,
        "subject": 0,
        "start_frame": 0,
        "frame_limit": 2,
        "seed": 7,
        "profile": TINY_PROFILE,
        "scene": SceneSettings(cloth=TINY_CLOTH),
        "output_dir": work,
    }
    fields.update(kw)
    return JobSpec(**fields)  # type: ignore[arg-type]


def copy_dataset(sample, dst: Path) -> Path:
    """A private copy of the pair sequence and its images (copies, not links: a test
    damages them) under ``dst``; returns the new dataset root."""
    seq = sample.sequence(PAIR)
    root = dst / "3DPW"
    pkl = root / "sequenceFiles" / seq.split / seq.path.name
    pkl.parent.mkdir(parents=True)
    shutil.copy(seq.path, pkl)
    shutil.copytree(sample.dataset_root / "imageFiles" / PAIR, root / "imageFiles" / PAIR)
    return root


def wait_for_job_process(job_file: Path, timeout: float = 60.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        pids = job_pids(job_file)
        if pids:
            return pids[0]
        time.sleep(0.01)
    raise AssertionError(f"no process of {job_file} appeared within {timeout} s")


class RunInThread:
    """:func:`run_blender` in a thread, so the test can act on the job's process."""

    def __init__(self, spec: JobSpec, **kw: object) -> None:
        self.result: JobResult | None = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(spec,), kwargs=kw, daemon=True)
        self._thread.start()

    def _run(self, spec: JobSpec, **kw: object) -> None:
        try:
            self.result = run_blender(spec, BlenderCall(**kw))  # type: ignore[arg-type]
        except BaseException as exc:  # handed to the test by join()
            self.error = exc

    def join(self, timeout: float = 300.0) -> JobResult:
        self._thread.join(timeout)
        assert not self._thread.is_alive(), f"run_blender still running after {timeout} s"
        if self.error is not None:
            raise self.error
        assert self.result is not None
        return self.result


# --- 1. out of memory only with evidence -------------------------------------------


def _events(path: Path, oom_kill: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"low 0\nhigh 0\nmax 12\noom 3\noom_kill {oom_kill}\noom_group_kill 0\n")


def _oom_control(path: Path, oom_kill: int | None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    text = "oom_kill_disable 0\nunder_oom 0\n"
    path.write_text(text if oom_kill is None else text + f"oom_kill {oom_kill}\n")


def test_cgroup_oom_counter_v2_v1_and_none(tmp_path: Path) -> None:
    """Each layout gives the counter it has, from the file named; none gives None."""
    proc = tmp_path / "proc_cgroup"
    proc.write_text("0::/\n")

    v2 = tmp_path / "v2"
    _events(v2 / "memory.events", 5)
    assert cgroup_oom_counter(v2, proc_cgroup=proc) == OomCounter(v2 / "memory.events", 5)
    # the process's own group comes first (a host without a cgroup namespace)
    proc.write_text("0::/farm.slice/worker-1.service\n")
    own = v2 / "farm.slice" / "worker-1.service" / "memory.events"
    _events(own, 2)
    assert cgroup_oom_counter(v2, proc_cgroup=proc) == OomCounter(own, 2)

    v1 = tmp_path / "v1"
    proc.write_text("4:memory:/farm/worker-1\n1:cpu,cpuacct:/farm/worker-1\n0::/\n")
    control = v1 / "memory" / "farm" / "worker-1" / "memory.oom_control"
    _oom_control(control, 3)
    (control.parent / "memory.failcnt").write_text("99\n")
    assert cgroup_oom_counter(v1, proc_cgroup=proc) == OomCounter(control, 3)
    # a kernel older than 4.13 has no oom_kill line: the limit's failure count stands in
    _oom_control(control, None)
    assert cgroup_oom_counter(v1, proc_cgroup=proc) == OomCounter(
        control.parent / "memory.failcnt", 99
    )
    # the mount's root when the named group is not there (a cgroup namespace)
    shutil.rmtree(v1 / "memory" / "farm")
    _oom_control(v1 / "memory" / "memory.oom_control", 1)
    assert cgroup_oom_counter(v1, proc_cgroup=proc) == OomCounter(
        v1 / "memory" / "memory.oom_control", 1
    )

    none = tmp_path / "none"
    (none / "unified").mkdir(parents=True)
    (none / "unified" / "cgroup.procs").write_text("1\n")
    assert cgroup_oom_counter(none, proc_cgroup=proc) is None
    assert cgroup_oom_counter(tmp_path / "missing", proc_cgroup=tmp_path / "nope") is None


def test_this_hosts_cgroup_counter_is_read() -> None:
    """Where the host has a memory controller (v1 or v2, as CI and these containers do),
    the real files are understood: the OOM verdict then rests on a counter."""
    has_v2 = Path("/sys/fs/cgroup/memory.events").is_file()
    has_v1 = Path("/sys/fs/cgroup/memory").is_dir()
    if not (has_v2 or has_v1):
        pytest.skip("no cgroup memory controller on this host")
    counter = cgroup_oom_counter()
    assert counter is not None and counter.count >= 0, counter


@pytest.mark.parametrize(
    ("signum", "before", "after", "expected"),
    [
        (signal.SIGKILL, None, None, FailureClass.KILLED),  # no counter: no evidence
        (signal.SIGKILL, 4, None, FailureClass.KILLED),
        (signal.SIGKILL, 4, 4, FailureClass.KILLED),  # a kill -9, not the OOM killer
        (signal.SIGKILL, 4, 5, FailureClass.OUT_OF_MEMORY),
        (signal.SIGTERM, 4, 5, FailureClass.KILLED),  # the OOM killer sends SIGKILL
        (signal.SIGSEGV, None, None, FailureClass.KILLED),
    ],
)
def test_signal_death_needs_evidence_to_be_oom(
    signum: int, before: int | None, after: int | None, expected: FailureClass
) -> None:
    src = Path("/sys/fs/cgroup/memory.events")
    b = None if before is None else OomCounter(src, before)
    a = None if after is None else OomCounter(src, after)
    assert signal_death_class(signum, b, a) is expected


def test_counters_of_different_files_are_not_compared() -> None:
    before = OomCounter(Path("/sys/fs/cgroup/memory/memory.failcnt"), 0)
    after = OomCounter(Path("/sys/fs/cgroup/memory/memory.oom_control"), 1)
    assert signal_death_class(signal.SIGKILL, before, after) is FailureClass.KILLED


@pytest.mark.parametrize("cgroup", ["none", "v1-unchanged", "v2-unchanged", "v2-oom", "v1-oom"])
def test_sigkilled_job_process(sample_root, tmp_path: Path, cgroup: str) -> None:
    """A real job process, SIGKILLed by the test while it starts: ``killed`` unless the
    (fake) cgroup's OOM counter went up meanwhile."""
    root = tmp_path / "cgroup"
    root.mkdir()
    counter: Path | None = None
    if cgroup.startswith("v2"):
        counter = root / "memory.events"
        _events(counter, 7)
    elif cgroup.startswith("v1"):
        counter = root / "memory" / "memory.oom_control"
        _oom_control(counter, 7)
    spec = make_spec(sample_root, tmp_path / "work")
    run = RunInThread(spec, cgroup_root=root, log_path=tmp_path / "job.log")
    pid = wait_for_job_process(spec.output_dir / SPEC_FILE)
    if cgroup.endswith("-oom"):
        assert counter is not None
        (_events if cgroup.startswith("v2") else _oom_control)(counter, 8)
    os.kill(pid, signal.SIGKILL)
    r = run.join()
    assert r.stop_reason is StopReason.ERROR
    if cgroup.endswith("-oom"):
        assert r.failure_class is FailureClass.OUT_OF_MEMORY, r.message
        assert str(counter) in r.message and "from 7 to 8" in r.message
    else:
        assert r.failure_class is FailureClass.KILLED, r.message
        assert r.message.startswith("Blender died of SIGKILL"), r.message


# --- 2. local disk errors are storage --------------------------------------------------


class SmallDisk:
    """A 64 KiB tmpfs mounted for one test: a real file system that really fills up."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fill(self) -> None:
        """Take every free byte (writes that would need more space now fail ENOSPC)."""
        fd = os.open(self.path / "filler", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        try:
            # Most of it at once (a test fills the disk while the job runs, so be quick),
            # then page by page to the last byte.
            st = os.statvfs(self.path)
            bulk = max(0, st.f_bavail * st.f_frsize - (1 << 20))
            if bulk:
                os.posix_fallocate(fd, 0, bulk)
                os.lseek(fd, 0, os.SEEK_END)
            while True:
                os.write(fd, b"\0" * 4096)
        except OSError as exc:
            assert exc.errno == errno.ENOSPC, exc
        finally:
            os.close(fd)


def mount_tmpfs(path: Path, size: str) -> None:
    """Mount a tmpfs of ``size`` on ``path``: root only, and asserted (see the module)."""
    assert os.geteuid() == 0, (
        "the disk-fault tests mount a small tmpfs and must run as root (CI and the dev"
        " containers do); they fail rather than skip so that the storage paths stay tested"
    )
    path.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
        capture_output=True,
        text=True,
    )
    assert mounted.returncode == 0, f"could not mount a tmpfs on {path}: {mounted.stderr}"


def unmount(path: Path) -> None:
    if subprocess.run(["umount", str(path)], capture_output=True).returncode != 0:
        subprocess.run(["umount", "-l", str(path)], check=False)  # a child still holds a file


@contextlib.contextmanager
def mounted_tmpfs(path: Path, size: str) -> Iterator[SmallDisk]:
    """A tmpfs of ``size`` mounted on ``path`` for the ``with`` block, unmounted after it."""
    mount_tmpfs(path, size)
    try:
        yield SmallDisk(path)
    finally:
        unmount(path)


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[SmallDisk]:
    """A 64 KiB tmpfs: room for a job's spec, not for its inputs."""
    with mounted_tmpfs(tmp_path / "small_disk", "64k") as disk:
        yield disk


@pytest.fixture
def work_disk(tmp_path: Path) -> Iterator[SmallDisk]:
    """A 32 MiB tmpfs: room for a tiny job of the sample (inputs.npz, the bodies' point
    caches, the renders) until a test fills it."""
    with mounted_tmpfs(tmp_path / "work_disk", "32m") as disk:
        yield disk


def _chatty_child(lines: int) -> subprocess.Popen:
    """A real process that writes far more than a pipe holds (64 KiB) and exits."""
    code = (
        "import sys\n"
        f"for i in range({lines}):\n"
        "    sys.stdout.write(f'line {i:06d} ' + 'x' * 200 + '\\n')\n"
    )
    return subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, bufsize=1
    )


def test_pump_drains_the_output_when_the_log_disk_is_full(small_disk: SmallDisk) -> None:
    small_disk.fill()
    log = JobLog(small_disk.path / "job.log")  # creating a file takes no data blocks
    child = _chatty_child(2000)  # ~420 KB: blocks for good if nobody reads
    tail: deque[str] = deque(maxlen=3)
    output = JobOutput(log, tail=tail)
    reader = threading.Thread(target=output.drain, args=(child.stdout,), daemon=True)
    reader.start()
    reader.join(timeout=60)
    assert not reader.is_alive(), "the reader stopped draining Blender's output"
    assert child.wait(timeout=30) == 0
    assert tail[-1].startswith("line 001999 "), list(tail)
    assert log.error is not None and log.error.errno == errno.ENOSPC
    log.close()
    assert (small_disk.path / "job.log").stat().st_size == 0


def test_pump_survives_a_log_closed_under_it(tmp_path: Path) -> None:
    """The reader's join has a timeout, so the log may be closed while it still reads:
    later lines are dropped from the log, never raised (ValueError on a closed file)."""
    log = JobLog(tmp_path / "job.log")
    log.write("before close\n")
    log.close()
    child = _chatty_child(500)
    tail: deque[str] = deque(maxlen=2)
    JobOutput(log, tail=tail).drain(child.stdout)  # in this thread: an exception fails the test
    assert child.wait(timeout=30) == 0
    assert tail[-1].startswith("line 000499 ")
    assert log.error is None
    assert (tmp_path / "job.log").read_text() == "before close\n"


def test_log_on_a_full_disk_fails_the_job_as_storage(
    sample_root, small_disk: SmallDisk, tmp_path: Path
) -> None:
    """A real job process whose log cannot be written: the job ends (the pipe is
    drained) and is a storage failure naming the log and the errno."""
    small_disk.fill()
    log_path = small_disk.path / "job.log"
    spec = make_spec(sample_root, tmp_path / "work", sequence="nowhere_00")  # fails fast
    r = run_blender(spec, BlenderCall(log_path=log_path, timeout_s=240))
    assert r.failure_class is FailureClass.STORAGE, r.message
    assert str(log_path) in r.message and "No space left on device" in r.message
    assert "bad_input" in r.message  # what Blender itself said is kept
    assert JobResult.model_validate_json((spec.output_dir / RESULT_FILE).read_text()).failure_class


def test_work_dir_on_a_full_disk_is_storage(
    sample_root, small_disk: SmallDisk, tmp_path: Path
) -> None:
    """The worker cannot write the job's spec into its work dir: storage, with the file."""
    small_disk.fill()
    spec = make_spec(sample_root, small_disk.path / "work")
    r = run_blender(spec, BlenderCall(log_path=tmp_path / "job.log"))
    assert r.failure_class is FailureClass.STORAGE, r.message
    assert str(spec.output_dir / SPEC_FILE) in r.message
    assert "[ENOSPC] No space left on device" in r.message
    assert not (tmp_path / "job.log").exists()  # Blender was never started


def test_unwritable_result_comes_back_on_stdout(
    sample_root, small_disk: SmallDisk, tmp_path: Path
) -> None:
    """The disk fills once the job process has started: it cannot write ``inputs.npz``
    (storage, before bpy) nor then ``result.json``, so it prints the result on stdout
    and the worker takes it from there (not ``internal``: "exited without a result")."""
    spec = make_spec(sample_root, small_disk.path / "work")
    log_path = tmp_path / "job.log"
    run = RunInThread(spec, log_path=log_path)
    wait_for_job_process(spec.output_dir / SPEC_FILE)
    small_disk.fill()
    r = run.join()
    assert r.failure_class is FailureClass.STORAGE, r.message
    assert str(spec.output_dir / "inputs.npz") in r.message, r.message
    assert "No space left on device" in r.message
    assert r.video == spec.video_name and r.spec_digest == spec.digest()
    assert not (spec.output_dir / RESULT_FILE).exists()
    log = log_path.read_text()
    assert RESULT_LINE_PREFIX in log
    assert f"could not write the result: disk error: {spec.output_dir / RESULT_FILE}" in log
    assert not list(spec.output_dir.glob("*.tmp*"))  # partial files removed


def _fill_at(disk: SmallDisk, stage: str) -> ProgressCallback:
    """A progress callback that fills ``disk`` at the job's first event of ``stage``."""
    done: list[bool] = []

    def on_progress(event: dict) -> None:
        if event.get("stage") == stage and not done:
            done.append(True)
            disk.fill()

    return on_progress


@pytest.mark.blender
def test_blender_writing_into_a_full_disk_is_storage(
    sample_root, work_disk: SmallDisk, tmp_path: Path
) -> None:
    """Real Blender: the work dir is full once the inputs are there, so the scene's
    body caches cannot be written: storage (was ``internal``: an OSError is no bug), and
    the result, which cannot be written either, still reaches the worker.

    The inputs are prepared before the job (Blender then loads them), and so is the
    spec file, which the worker rewrites in place with the same bytes; then the disk
    is filled. Filling it from the progress event "prepared" raced the body caches'
    writes, and CI once saw them written first."""
    spec = make_spec(sample_root, work_disk.path / "work")
    spec.output_dir.mkdir(parents=True)
    prepare_job_inputs(spec).save(spec.output_dir / INPUTS_FILE)
    (spec.output_dir / SPEC_FILE).write_text(spec.model_dump_json(indent=2))
    work_disk.fill()
    log_path = tmp_path / "job.log"
    r = run_blender(spec, BlenderCall(log_path=log_path, timeout_s=240))
    assert r.failure_class is FailureClass.STORAGE, r.message
    assert r.message == (
        f"disk error: {spec.output_dir} (the job's work dir): [ENOSPC] No space left on device"
    )
    assert (spec.output_dir / "inputs.npz").is_file()  # it failed past its inputs, in Blender
    assert RESULT_LINE_PREFIX in log_path.read_text()


@pytest.mark.blender
def test_render_written_on_a_full_disk_is_storage(
    sample_root, work_disk: SmallDisk, tmp_path: Path
) -> None:
    """Real Blender and Cycles: the disk fills while the blanket settles. Cycles says
    the frame rendered and leaves an empty PNG; the job must not end well (compositing
    would then call the empty render a bad input, never retried): storage, naming it."""
    spec = make_spec(sample_root, work_disk.path / "work")
    r = run_blender(
        spec, BlenderCall(on_progress=_fill_at(work_disk, "settle"), log_path=tmp_path / "job.log")
    )
    assert r.failure_class is FailureClass.STORAGE, r.message
    assert r.stop_reason is StopReason.ERROR
    render = spec.output_dir / RENDER_PATTERN.format(frame=0)
    assert f"first {render}: empty" in r.message, r.message


# --- 3. the job's own images, decoded, before bpy ---------------------------------------

_DRIVER = (
    "import sys\n"
    "from blender_jobs.__main__ import main\n"
    "rc = main(['blender_jobs', sys.argv[1]])\n"
    "print('bpy imported:', 'bpy' in sys.modules)\n"
    "sys.exit(rc)\n"
)


@pytest.mark.parametrize("damage", ["missing", "garbage"])
def test_bad_image_of_the_job_fails_before_bpy(sample_root, tmp_path: Path, damage: str) -> None:
    """The job process's own entry point on a copy whose frame 25 is damaged: a job
    over frames 20-29 fails bad_input naming the image, and never imports bpy."""
    root = copy_dataset(sample_root, tmp_path)
    image = root / "imageFiles" / PAIR / "image_00025.jpg"
    if damage == "missing":
        image.unlink()
    else:
        image.write_bytes(os.urandom(4096))
    spec = make_spec(
        sample_root, tmp_path / "work", dataset_root=root, start_frame=20, frame_limit=10
    )
    spec.output_dir.mkdir()
    job = spec.output_dir / SPEC_FILE
    job.write_text(spec.model_dump_json())
    proc = subprocess.run(
        [sys.executable, "-c", _DRIVER, str(job)], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "bpy imported: False" in proc.stdout
    r = JobResult.model_validate_json((spec.output_dir / RESULT_FILE).read_text())
    assert r.failure_class is FailureClass.BAD_INPUT
    assert str(image) in r.message and "frame 25" in r.message, r.message
    assert ("missing" if damage == "missing" else "unreadable") in r.message


@pytest.mark.blender
def test_damaged_image_elsewhere_does_not_fail_the_job(sample_root, tmp_path: Path) -> None:
    """The same damage, a job over frames 0-1: it goes past its inputs into Blender
    (stopped there by a SIGTERM at the prepared event: the scene is not what is tested)."""
    root = copy_dataset(sample_root, tmp_path)
    (root / "imageFiles" / PAIR / "image_00025.jpg").unlink()
    (root / "imageFiles" / PAIR / "image_00030.jpg").write_bytes(b"not a jpeg")
    spec = make_spec(sample_root, tmp_path / "work", dataset_root=root, frame_limit=2)
    events: list[dict] = []
    cancel = threading.Event()

    def on_progress(event: dict) -> None:
        events.append(event)
        if event.get("stage") == "prepared":
            cancel.set()

    r = run_blender(spec, BlenderCall(on_progress=on_progress, cancel=cancel, timeout_s=240))
    assert [e["stage"] for e in events][:1] == ["prepared"], r.message
    assert r.failure_class is FailureClass.KILLED, r.message  # cancelled, not bad input


# --- 4. ``farm job`` exits non-zero without a video --------------------------------------


def _result(reason: StopReason, failure: FailureClass | None, frames: list[int]) -> JobResult:
    return JobResult(
        spec_digest="d",
        video="v",
        frames_written=frames,
        stop_reason=reason,
        failure_class=failure,
        message="m",
        timings=StageTimings(),
        blanket_color=(0.0, 0.0, 0.0),
    )


@pytest.mark.parametrize(
    ("reason", "failure", "frames", "code"),
    [
        (StopReason.FRAME_LIMIT, None, [0, 1], 0),
        (StopReason.END_OF_SEQUENCE, None, [3], 0),
        (StopReason.SIMULATION_UNSTABLE, FailureClass.SIMULATION, [], 1),  # while settling
        (StopReason.SIMULATION_UNSTABLE, FailureClass.SIMULATION, [0, 1], 1),
        (StopReason.INVALID_CAMERA_POSE, None, [], 1),  # no frame: no video
        (StopReason.BLANKET_FELL_OFF, None, [], 1),
        (StopReason.ERROR, FailureClass.STORAGE, [], 1),
        (StopReason.ERROR, FailureClass.BAD_INPUT, [], 2),
    ],
)
def test_job_exit_code(
    reason: StopReason, failure: FailureClass | None, frames: list[int], code: int
) -> None:
    assert job_exit_code(_result(reason, failure, frames)) == code


@pytest.mark.blender
def test_farm_job_without_a_frame_exits_non_zero(sample_root, tmp_path: Path) -> None:
    """A real ``farm job`` whose start frame has an invalid camera pose: Blender stops
    before the first frame (a completed stop reason, no frame): exit 1, nothing promoted."""
    from typer.testing import CliRunner

    from farm.cli import app

    first_invalid = sample_root.sequence(PAIR).invalid_frames[0][0]
    out = tmp_path / "out"
    args = [
        "job", str(sample_root.dataset_root), "--smpl", str(sample_root.smpl_dir),
        "--sequence", PAIR, "--subject", "0", "--start", str(first_invalid),
        "--out", str(out), "--frames", "2", "--profile", "fast", "--grid", "3",
        "--scale", "0.1",
    ]  # fmt: skip
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 1, res.output
    assert "invalid_camera_pose" in res.output and "no frame written" in res.output
    assert not (out / "test" / PAIR).exists()  # no video promoted
