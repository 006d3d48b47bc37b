"""Submitting a run: plan it, record it in the ledger, queue its new jobs, publish them.

The order matters for crashes: the ledger learns about a job (state ``queued``) before
its message is published, batch by batch (one script adds 500 jobs, one LPUSH publishes
their messages: :func:`farm.broker.celery_app.publish_jobs`). A publisher that dies in
between leaves queued jobs without messages, which the reconciliation of any worker
re-publishes; the other order could leave messages for jobs the ledger has never heard
of. Re-submitting publishes nothing: only the jobs the ledger did not have are added,
and only those are published.

Runs never share videos. Two runs in one output root that render the same subject of
the same sequence would write the same folder names (``<split>/<sequence>/<video>``),
so the second is refused here, naming the first: resume that run by its name, or give
the new one an output root of its own.
"""

from __future__ import annotations

import getpass
import re
import socket
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from farm.scheduler.ledger import JobState, Ledger, LedgerError
from farm.scheduler.plan import ROOT_FIELDS, Plan, RunSettings, plan_run
from farm.scheduler.priority import RunPriority
from farm.storage.output_root import OutputRoot
from farm.storage.run_roots import relocate_run_roots


@dataclass
class SubmitResult:
    run: RunSettings
    new_run: bool
    planned: int  # jobs in the plan
    added: list[str] = field(default_factory=list)  # jobs that were new to the ledger
    tracks: int = 0
    sequences: int = 0
    bad_sequences: list[tuple[str, str, str]] = field(default_factory=list)
    relocated: str = ""  # what a relocation changed (other roots than the recorded ones)


def _publish_written(wrote: Future[list[str]], publish: Callable[[list[str]], None]) -> list[str]:
    ids = wrote.result()
    if ids:
        publish(ids)
    return ids


def submitter() -> str:
    """``user@host``: who submits, when no name is given."""
    try:
        user = getpass.getuser()
    except (KeyError, OSError):
        user = "unknown"
    return f"{user}@{socket.gethostname()}"


def submit_run(
    ledger: Ledger,
    run: RunSettings,
    publish: Callable[[list[str]], None],
    *,
    plan: Plan | None = None,
    batch: int = 500,
    priority: RunPriority | None = None,
    by: str = "",
    output: OutputRoot | None = None,
) -> SubmitResult:
    """Plan ``run`` (unless a plan is given) and enqueue whatever the ledger lacks.

    Submitting the same run twice adds nothing; the same name with other settings is
    refused by :meth:`Ledger.create_run`. The same settings with another dataset root
    or SMPL folder relocate the run (:func:`relocate`): its unfinished jobs read from
    the new ones. ``priority`` (recorded as set ``by``) is the run's before its jobs
    are published, so their messages carry it. ``output``: the run's output root, whose
    recorded roots a relocation rewrites.
    """
    if plan is None:
        plan = plan_run(run)
    refuse_shared_videos(ledger, run, plan)
    new_run = ledger.create_run(run, who=by or submitter())
    relocated = "" if new_run else relocate(ledger, run, publish, by=by, output=output)
    if priority is not None:
        ledger.set_run_priority(run.name, priority, who=by)
    added: list[str] = []
    todo = ledger.new_jobs(plan.jobs)
    # A pipeline of three lanes, each in order: this thread builds batch k + 1's ledger
    # arguments while one thread waits on the ledger's script for batch k (the GIL is
    # free while it waits on Redis) and another publishes batch k - 1's messages, each
    # batch only after its own ledger write has returned.
    writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="submit-ledger")
    sender = ThreadPoolExecutor(max_workers=1, thread_name_prefix="submit-publish")
    inflight: deque[Future[list[str]]] = deque()
    try:
        for i in range(0, len(todo), batch):
            wrote = writer.submit(
                ledger.add_job_args, ledger.job_args(todo[i : i + batch]), enqueue=True
            )
            inflight.append(sender.submit(_publish_written, wrote, publish))
            while len(inflight) > 2:
                added += inflight.popleft().result()
        while inflight:
            added += inflight.popleft().result()
    finally:
        # After a failure nothing more is written or sent; what was written and not
        # sent is queued without a message, which reconciliation publishes.
        writer.shutdown(cancel_futures=True)
        sender.shutdown(cancel_futures=True)
    return SubmitResult(
        run=run,
        new_run=new_run,
        planned=len(plan.jobs),
        added=added,
        tracks=plan.tracks,
        sequences=plan.sequences,
        bad_sequences=list(plan.bad_sequences),
        relocated=relocated,
    )


def relocate(
    ledger: Ledger,
    run: RunSettings,
    publish: Callable[[list[str]], None],
    *,
    by: str = "",
    output: OutputRoot | None = None,
) -> str:
    """Point an existing run at ``run``'s roots if they are not the recorded ones (a
    dataset or SMPL folder that moved, or was given wrong): its unfinished jobs are
    rewritten, those that failed as ``bad_input`` (a missing model, say) are queued
    again with their failure history cleared and published, the run's record says so
    (``relocated_at``, ``_by``, ``_from``), and so do the run's recorded roots in
    ``output``. Returns what changed ("" when nothing did)."""
    recorded = ledger.get_run(run.name)
    if recorded is None or recorded.roots() == run.roots():
        return ""
    jobs = ledger.relocate_run(run, who=by)
    failed = [i for i, _ in ledger.state_members(run.name, JobState.FAILED)]
    rows = ledger.field_rows(failed, ("failure_class",))
    bad = [i for i, f in zip(failed, rows, strict=True) if f["failure_class"] == "bad_input"]
    requeued = ledger.requeue(bad, who=by) if bad else []
    if requeued:
        publish(requeued)
    changed = [
        f"{label} {getattr(recorded, f)} -> {getattr(run, f)}"
        for f, label in zip(ROOT_FIELDS, ("dataset root", "SMPL folder"), strict=True)
        if getattr(recorded, f) != getattr(run, f)
    ]
    what = "; ".join(changed)
    if output is not None:
        relocate_run_roots(output, run.name, run.dataset_root, run.smpl_dir)
    again = f", {len(requeued)} failed as bad_input queued again" if requeued else ""
    return f"relocated ({what}): {len(jobs)} unfinished jobs read from there now{again}"


_START = re.compile(r"_f\d+$")


def _same_root(a: Path | str, b: Path | str) -> bool:
    if isinstance(a, Path) and isinstance(b, Path):
        return a.resolve() == b.resolve()
    return str(a).rstrip("/") == str(b).rstrip("/")


def _tracks_of_ids(ids: list[str], run: str) -> set[tuple[str, str]]:
    """``(split, <sequence>_s<subject>)`` of job ids ``<run>/<split>/<video>``."""
    out = set()
    for job_id in ids:
        split, _, video = job_id[len(run) + 1 :].partition("/")
        out.add((split, _START.sub("", video)))
    return out


def refuse_shared_videos(ledger: Ledger, run: RunSettings, plan: Plan) -> None:
    """Raise :class:`LedgerError` if another run in the ledger writes into the same
    output root and renders any subject track this plan renders (its videos, the
    follow-ups included, would have the same names as this run's)."""
    mine = {(j.spec.split, _START.sub("", j.spec.video_name)) for j in plan.jobs}
    if not mine:
        return
    for other in ledger.runs():
        if other == run.name:
            continue
        settings = ledger.get_run(other)
        if settings is None or not _same_root(settings.output_root, run.output_root):
            continue
        shared = sorted(mine & _tracks_of_ids(list(ledger.iter_jobs(other)), other))
        if shared:
            split, track = shared[0]
            more = f" and {len(shared) - 1} more subject tracks" if len(shared) > 1 else ""
            raise LedgerError(
                f"output root {run.output_root} already holds run {other!r}, which renders"
                f" the same videos ({split}/{track}_f*{more}); two runs there would write"
                f" the same folders. Resume it with --run {other}, or give run"
                f" {run.name!r} another output root (--out)"
            )
