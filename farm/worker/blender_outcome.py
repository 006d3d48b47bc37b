"""The job's result from how its Blender ended: our own kill, ``result.json``, the
result line it printed when it could not write the file, or its exit status (a death
by a signal classed with the cgroup's OOM evidence).
"""

from __future__ import annotations

import signal
from dataclasses import dataclass
from pathlib import Path

from farm.contract import FailureClass, JobResult, JobSpec
from farm.worker.blender_call import BlenderCall
from farm.worker.cgroup_oom import OomCounter, cgroup_oom_counter, signal_death_class
from farm.worker.job_output import os_error_text


@dataclass(frozen=True)
class BlenderEnd:
    """How one Blender run ended, as the supervision saw it."""

    rc: int  # exit status (negative: the signal it died of)
    why_killed: FailureClass | None  # why we killed it (None: not by us)
    result_lines: tuple[str, ...]  # results printed because result.json could not be written
    last_output: str  # the tail of its output
    oom_before: OomCounter | None  # the cgroup's OOM counter before it started
    elapsed_s: float


def job_result_of(
    spec: JobSpec, call: BlenderCall, end: BlenderEnd, result_file: Path
) -> JobResult:
    """The job's result from how Blender ended: our own kill, ``result.json``, the
    result line it printed when it could not write the file, or its exit status."""
    rc, elapsed, last = end.rc, end.elapsed_s, end.last_output
    if end.why_killed is FailureClass.TIMEOUT:
        return JobResult.failure(
            spec,
            end.why_killed,
            f"timed out after {call.timeout_s:.0f} s and was killed",
            elapsed,
        )
    if end.why_killed is FailureClass.KILLED:
        return JobResult.failure(spec, end.why_killed, "cancelled and killed", elapsed)
    try:
        text: str | None = result_file.read_text()
    except FileNotFoundError:
        text = None
    except OSError as exc:
        return JobResult.failure(
            spec, FailureClass.STORAGE, f"could not read {os_error_text(exc, result_file)}", elapsed
        )
    if text is not None:
        try:
            return JobResult.model_validate_json(text)
        except ValueError as exc:
            return JobResult.failure(
                spec, FailureClass.INTERNAL, f"unreadable {result_file}: {exc}", elapsed
            )
    if end.result_lines:  # Blender could not write result.json and printed its result instead
        try:
            return JobResult.model_validate_json(end.result_lines[-1])
        except ValueError as exc:
            return JobResult.failure(
                spec,
                FailureClass.INTERNAL,
                f"Blender exited with status {rc} without {result_file} and with an"
                f" unreadable result line: {exc}",
                elapsed,
            )
    if rc < 0:
        return _death_by_signal(spec, call, end, signal.Signals(-rc))
    return JobResult.failure(
        spec,
        FailureClass.INTERNAL,
        f"Blender exited with status {rc} without writing {result_file}; last output:\n{last}",
        elapsed,
    )


def _death_by_signal(
    spec: JobSpec, call: BlenderCall, end: BlenderEnd, sig: signal.Signals
) -> JobResult:
    """A Blender that died of ``sig`` without a result: out of memory with the cgroup's
    evidence, a kill otherwise (the message says which evidence was missing)."""
    oom_before, last = end.oom_before, end.last_output
    oom_after = cgroup_oom_counter(call.cgroup_root)
    failure = signal_death_class(sig, oom_before, oom_after)
    if failure is FailureClass.OUT_OF_MEMORY:
        assert oom_before is not None and oom_after is not None
        return JobResult.failure(
            spec,
            failure,
            f"Blender was killed by {sig.name} without a result while the cgroup's"
            f" out-of-memory counter {oom_after.source} went from {oom_before.count}"
            f" to {oom_after.count}; last output:\n{last}",
            end.elapsed_s,
        )
    if sig == signal.SIGKILL:
        evidence = (
            "no cgroup out-of-memory counter readable"
            if oom_before is None or oom_after is None
            else f"{oom_after.source} counted no out-of-memory kill"
        )
        why = f" ({evidence}, so not classed out of memory)"
    else:
        why = ""
    return JobResult.failure(
        spec,
        failure,
        f"Blender died of {sig.name}{why}; last output:\n{last}",
        end.elapsed_s,
    )
