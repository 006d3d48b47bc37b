"""The render-device probe (a sick GPU worker must not eat the queue).

Real Blender throughout: ``python -m blender_jobs.probe`` renders one 16x16 Cycles
frame, run through :func:`farm.worker.device_probe.probe_device` exactly as a worker
runs it. This machine has no GPU and no CUDA, so the CUDA probe must fail, clearly
and quickly; the drill hook ``FARM_INJECT_DEVICE_FAULT`` must make the CPU probe, and
a real job, fail with the device failure class, and stop doing so once its file is
gone; a probe that outlives its timeout must be a failed probe that leaves no process.
"""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from farm.contract import RESULT_FILE, FailureClass, JobResult, JobSpec, StopReason
from farm.errors import FarmError, SettingsError
from farm.worker import device_probe
from farm.worker.device_probe import (
    PROBE_PREFIX,
    DeviceProbeFailed,
    ProbeResult,
    check_device,
    probe_device,
    run_probe_command,
)

pytestmark = pytest.mark.blender

INJECT = "FARM_INJECT_DEVICE_FAULT"
#: Generous for a probe that takes about a second on a CPU, on shared cores.
PROBE_TIMEOUT_S = 60.0


@pytest.fixture
def no_injection(monkeypatch: pytest.MonkeyPatch) -> None:
    """No injected fault from the caller's environment (a drill left running)."""
    monkeypatch.delenv(INJECT, raising=False)


def _group_members(pgid: int) -> list[psutil.Process]:
    """Live (not zombie) processes of the process group ``pgid``."""
    found = []
    for p in psutil.process_iter(["status"]):
        try:
            if os.getpgid(p.pid) == pgid and p.info["status"] != psutil.STATUS_ZOMBIE:
                found.append(p)
        except (ProcessLookupError, psutil.Error):
            continue
    return found


def _gone(pid: int, within_s: float = 10.0) -> bool:
    """True once ``pid`` no longer exists or is only a zombie waiting for init."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            if psutil.Process(pid).status() == psutil.STATUS_ZOMBIE:
                return True
        except psutil.NoSuchProcess:
            return True
        time.sleep(0.05)
    return False


def test_prefix_matches_the_probe_which_loads_no_blender_on_import() -> None:
    # In a fresh interpreter: another test of this session may have loaded bpy.
    code = (
        "import sys\n"
        "from blender_jobs.probe import PROBE_PREFIX\n"
        "assert 'bpy' not in sys.modules, 'importing the probe loaded bpy'\n"
        "print(repr(PROBE_PREFIX))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == repr(PROBE_PREFIX)


def test_cpu_probe_succeeds(no_injection: None) -> None:
    r = probe_device("cpu", None, 0, timeout_s=PROBE_TIMEOUT_S)
    assert r.ok, r.error
    assert r.error is None and r.exit_code == 0
    assert r.requested == "cpu" and r.device == "CPU"
    assert r.devices and all(isinstance(d, str) and d for d in r.devices)
    assert r.seconds > 0 and r.render_seconds is not None and r.render_seconds > 0
    assert r.blender is not None and r.blender.startswith("5.")
    assert check_device("cpu", None, 1, timeout_s=PROBE_TIMEOUT_S).ok  # fixed threads too


def test_probe_prints_one_prefixed_json_line(no_injection: None) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "blender_jobs.probe", "--device", "cpu"],
        capture_output=True,
        text=True,
        timeout=PROBE_TIMEOUT_S,
        stdin=subprocess.DEVNULL,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(PROBE_PREFIX)]
    assert len(lines) == 1
    report = json.loads(lines[0][len(PROBE_PREFIX) :])
    assert report["ok"] is True and report["error"] is None and report["seconds"] > 0


def test_cuda_probe_fails_clearly_on_a_machine_without_cuda(no_injection: None) -> None:
    if Path("/dev/nvidiactl").exists():
        pytest.skip("this machine has an NVIDIA driver: the CUDA probe may pass")
    started = time.monotonic()
    r = probe_device("cuda", None, 0, timeout_s=PROBE_TIMEOUT_S)
    assert time.monotonic() - started < PROBE_TIMEOUT_S
    assert not r.ok and r.device is None
    assert r.exit_code == 1, r.error  # the device's fault, not a crash or a timeout
    assert r.error is not None and "cuda" in r.error.lower() and "no CUDA GPU" in r.error
    with pytest.raises(DeviceProbeFailed) as info:
        check_device("cuda", 0, 0, timeout_s=PROBE_TIMEOUT_S)
    msg = str(info.value)
    assert isinstance(info.value, FarmError)
    assert msg.startswith("render device cuda:0 failed its probe: ") and "no CUDA GPU" in msg
    # Celery pickles exceptions: it must come back with its result.
    again = pickle.loads(pickle.dumps(info.value))
    assert str(again) == msg and again.result == info.value.result


def test_injected_fault_fails_the_probe_until_the_file_is_removed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    flag = tmp_path / "sick-gpu"
    monkeypatch.setenv(INJECT, str(flag))
    assert probe_device("cpu", None, 0, timeout_s=PROBE_TIMEOUT_S).ok, "no file, no fault"
    flag.touch()
    r = probe_device("cpu", None, 0, timeout_s=PROBE_TIMEOUT_S)
    assert not r.ok and r.exit_code == 1
    assert r.error == f"injected device fault ({flag} exists)"
    flag.unlink()
    assert probe_device("cpu", None, 0, timeout_s=PROBE_TIMEOUT_S).ok


def test_injected_fault_fails_a_job_with_the_device_class(
    sample_root, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The same hook, read by a real job's select_device: failure class ``device``."""
    seq = sample_root.sequences[0]
    spec = JobSpec(
        dataset_root=sample_root.dataset_root,
        smpl_dir=sample_root.smpl_dir,
        split=seq.split,
        sequence=seq.name,
        subject=0,
        start_frame=0,
        frame_limit=1,
        seed=1,
        output_dir=tmp_path / "work",
    )
    spec.output_dir.mkdir()
    job = spec.output_dir / "job.json"
    job.write_text(spec.model_dump_json())
    flag = tmp_path / "sick-gpu"
    flag.touch()
    env = {**os.environ, INJECT: str(flag)}
    proc = subprocess.run(
        [sys.executable, "-m", "blender_jobs", str(job)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        stdin=subprocess.DEVNULL,
    )
    assert proc.returncode == 1, proc.stdout + proc.stderr
    r = JobResult.model_validate_json((spec.output_dir / RESULT_FILE).read_text())
    assert r.stop_reason is StopReason.ERROR and r.failure_class is FailureClass.DEVICE
    assert r.message == f"injected device fault ({flag} exists)"


def test_timeout_is_a_failed_probe_and_kills_the_group(
    no_injection: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    started: list[subprocess.Popen[str]] = []
    spawn = device_probe.popen_group

    def recording_spawn(argv: list[str]) -> subprocess.Popen[str]:
        proc = spawn(argv)
        started.append(proc)
        return proc

    monkeypatch.setattr(device_probe, "popen_group", recording_spawn)
    r = probe_device("cpu", None, 0, timeout_s=0.01)
    assert not r.ok and r.exit_code is None
    assert r.error is not None and r.error.startswith(
        "the probe did not finish within 0.01 s and was killed"
    )
    assert r.seconds < 30
    (proc,) = started
    assert proc.returncode is not None, "the probe was reaped"
    assert not _group_members(proc.pid), "nothing of the probe's process group is left"
    me = psutil.Process()
    assert not [c for c in me.children(recursive=True) if "blender_jobs.probe" in c.cmdline()]


def test_timeout_kills_children_of_the_probe_too() -> None:
    """A grandchild in the probe's group (a driver helper, say) dies with it."""
    script = (
        "import subprocess, sys, time\n"
        "c = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)'])\n"
        "print('GRANDCHILD', c.pid, flush=True)\n"
        "time.sleep(120)\n"
    )
    r = run_probe_command([sys.executable, "-c", script], "cpu", timeout_s=3.0)
    assert not r.ok and r.error is not None and "did not finish within 3 s" in r.error
    words = r.error.split()
    pid = int(words[words.index("GRANDCHILD") + 1])
    assert _gone(pid), f"grandchild {pid} outlived the probe's timeout"


def test_a_crash_without_a_result_line_is_a_failed_probe() -> None:
    script = "import sys\nprint('loading the driver')\nprint('Segfault here', file=sys.stderr)\n"
    r = run_probe_command([sys.executable, "-c", script + "sys.exit(3)"], "cuda", timeout_s=30)
    assert not r.ok and r.exit_code == 3
    assert r.error is not None and "exited with status 3 without a result line" in r.error
    assert "loading the driver" in r.error and "Segfault here" in r.error
    killed = run_probe_command(
        [sys.executable, "-c", "import os, signal; os.kill(os.getpid(), signal.SIGSEGV)"],
        "cuda",
        timeout_s=30,
    )
    assert not killed.ok and killed.error is not None and "died of SIGSEGV" in killed.error


def test_unknown_device_is_a_settings_error() -> None:
    with pytest.raises(SettingsError, match="unknown render device 'tpu'"):
        probe_device("tpu", None, 0)


def test_probe_result_is_frozen() -> None:
    r = ProbeResult(True, "cpu", "CPU", ("x",), 1.0, None)
    with pytest.raises(AttributeError):
        r.ok = False  # type: ignore[misc]
