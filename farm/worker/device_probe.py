"""Does the render device work? Ask a throwaway Blender process before taking jobs.

A worker whose GPU is missing, hidden by ``CUDA_VISIBLE_DEVICES``, or broken fails
every job it takes within seconds, and a fast-failing worker takes jobs faster than
healthy ones: it drains the queue into failed attempts ("a sick GPU worker
eats the queue"). :func:`check_device` runs ``python -m blender_jobs.probe`` (one
16x16 Cycles frame on the requested device, chosen by the same ``select_device`` as
the jobs, so the GPU index, ``CUDA_VISIBLE_DEVICES`` and the drill hook
``FARM_INJECT_DEVICE_FAULT`` all apply) and raises :class:`DeviceProbeFailed` when it
does not work, so the worker refuses to start instead of failing jobs.

bpy is never imported here: the probe is a child process in its own process group
(``child_preexec``), killed as a group when it outlives its timeout, since a hung
driver call cannot be interrupted from inside. The probe's result line starts with
:data:`farm.contract.PROBE_PREFIX`, which both sides import.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from farm.contract import PROBE_PREFIX, RenderDevice
from farm.errors import FarmError, SettingsError
from farm.util.child_process import popen_group, stop_group

#: Default limit: a CPU probe takes about a second, a GPU one a few more the first time
#: (kernel load); two minutes is far past healthy and short enough for a start-up check.
DEFAULT_TIMEOUT_S = 120.0
#: Seconds between SIGTERM and SIGKILL of a probe that timed out: it has nothing to save.
KILL_GRACE_S = 2.0
#: Seconds to wait for a SIGKILLed probe to go before giving up on reaping it.
KILL_WAIT_S = 10.0
#: Output lines kept for the error message of a probe that gave no result line.
_TAIL_LINES = 20


@dataclass(frozen=True)
class ProbeResult:
    """What one probe found. ``seconds`` is the caller's wall time (interpreter start
    included, and always known, even for a probe that was killed); ``render_seconds``
    is the one frame's render time as the probe measured it (None when it got no
    further). ``devices`` names the devices of the requested type that Cycles saw."""

    ok: bool
    requested: str
    device: str | None
    devices: tuple[str, ...]
    seconds: float
    error: str | None
    render_seconds: float | None = None
    blender: str | None = None
    exit_code: int | None = None


class DeviceProbeFailed(FarmError):
    """The worker's render device failed its start-up probe: take no jobs on it."""

    def __init__(self, result: ProbeResult):
        self.result = result
        super().__init__(
            f"render device {result.requested} failed its probe: {result.error}"
            f" (probe took {result.seconds:.1f} s)"
        )

    def __reduce__(self) -> tuple[Any, ...]:
        # Rebuilt from the result, not from the message (Celery and multiprocessing
        # pickle exceptions; the default would call __init__ with the message).
        return (type(self), (self.result,))


def _signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def _requested(device: str, gpu: int | None) -> str:
    return device + ("" if gpu is None else f":{gpu}")


def probe_argv(device: str, gpu: int | None, threads: int) -> list[str]:
    """The probe's command line, run with this interpreter (the one the jobs use)."""
    try:
        name = RenderDevice(device).value
    except ValueError:
        raise SettingsError(
            f"unknown render device {device!r}; expected one of {[d.value for d in RenderDevice]}"
        ) from None
    argv = [sys.executable, "-m", "blender_jobs.probe", "--device", name]
    if gpu is not None:
        argv += ["--gpu", str(int(gpu))]
    if threads:
        argv += ["--threads", str(int(threads))]
    return argv


def _read(stream: Any, tail: deque[str], found: list[str]) -> None:
    for line in stream:
        line = line.rstrip("\n")
        if line.startswith(PROBE_PREFIX):
            found.append(line[len(PROBE_PREFIX) :])
        else:
            tail.append(line)


def run_probe_command(argv: list[str], requested: str, timeout_s: float) -> ProbeResult:
    """Run a probe command line and turn whatever happens into a :class:`ProbeResult`
    (never raises for what the child did: a crash, a missing or malformed result line
    and a timeout are failed probes whose error holds the child's last output lines).

    Call it from the main thread: the child's parent-death signal fires when the
    thread that started it exits.
    """
    started = time.monotonic()
    tail: deque[str] = deque(maxlen=_TAIL_LINES)
    found: list[str] = []
    try:
        proc = popen_group(argv)
    except OSError as exc:
        return ProbeResult(False, requested, None, (), 0.0, f"could not start the probe: {exc}")
    reader = threading.Thread(target=_read, args=(proc.stdout, tail, found), daemon=True)
    reader.start()
    timed_out, reaped = False, True
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        timed_out = True
        reaped = stop_group(proc, KILL_GRACE_S, KILL_WAIT_S)
    except BaseException:  # interrupted (KeyboardInterrupt): leave nothing running
        stop_group(proc, KILL_GRACE_S, KILL_WAIT_S)
        raise
    # The group is dead, so the pipe is closed unless something escaped the group.
    reader.join(timeout=5.0)
    seconds = time.monotonic() - started
    rc = proc.returncode
    last = "\n".join(tail) or "(no output)"

    def failed(error: str) -> ProbeResult:
        return ProbeResult(False, requested, None, (), seconds, error, exit_code=rc)

    if timed_out:
        stuck = "" if reaped else f" (still there {KILL_WAIT_S:g} s after SIGKILL: a stuck driver?)"
        return ProbeResult(
            False,
            requested,
            None,
            (),
            seconds,
            f"the probe did not finish within {timeout_s:g} s and was killed{stuck};"
            f" last output:\n{last}",
            exit_code=None,
        )
    if not found:
        how = f"died of {_signal_name(-rc)}" if rc < 0 else f"exited with status {rc}"
        return failed(f"the probe {how} without a result line; last output:\n{last}")
    try:
        report = json.loads(found[-1])
        ok = bool(report["ok"])
        device = report.get("device")
        devices = tuple(str(d) for d in report.get("devices") or ())
        error = report.get("error")
    except (ValueError, KeyError, TypeError) as exc:
        return failed(f"unreadable probe result {found[-1]!r} ({exc}); last output:\n{last}")
    if ok and rc != 0:
        ok, error = False, f"the probe reported success but exited with status {rc}"
    if not ok and not error:
        error = f"the probe failed without saying why (status {rc}); last output:\n{last}"
    return ProbeResult(
        ok,
        requested,
        None if device is None else str(device),
        devices,
        seconds,
        None if ok else str(error),
        render_seconds=report.get("render_seconds"),
        blender=report.get("blender"),
        exit_code=rc,
    )


def probe_device(
    device: str, gpu: int | None, threads: int, *, timeout_s: float = DEFAULT_TIMEOUT_S
) -> ProbeResult:
    """Render one tiny frame on ``device`` (``cpu``, ``cuda``, ``optix``; GPU ``gpu``
    among the visible ones, all of them when None) in a fresh Blender process.

    Raises :class:`~farm.errors.SettingsError` only for an unknown device name; every
    failure of the device or the probe is a ``ProbeResult`` with ``ok`` False.
    """
    argv = probe_argv(device, gpu, threads)
    return run_probe_command(argv, _requested(argv[4], gpu), timeout_s)


def check_device(
    device: str, gpu: int | None, threads: int, *, timeout_s: float = DEFAULT_TIMEOUT_S
) -> ProbeResult:
    """:func:`probe_device`, raising :class:`DeviceProbeFailed` unless the device works:
    what a worker calls before it takes its first job."""
    result = probe_device(device, gpu, threads, timeout_s=timeout_s)
    if not result.ok:
        raise DeviceProbeFailed(result)
    return result
