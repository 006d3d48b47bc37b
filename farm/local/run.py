"""The whole farm on one machine: ``farm run DATASET --smpl DIR --out OUT``.

Local mode is cluster mode in miniature, with the same parts: a real Redis server (the
embedded one, its data in ``OUT/.farm/redis`` with append-only persistence), the same
ledger, and N real ``farm worker`` processes. The process running :func:`run_local`
owns them all: it starts the server, plans and submits the run, starts the workers,
reaps and reconciles like any worker, shows progress until every job is terminal, then
stops the workers and shuts the server down cleanly. A stopped run is resumed by the
same command: the server reloads its data, nothing is planned twice, and jobs left
running by the previous owner come back when their leases expire.

``OUT/.farm/redis.json`` says how to reach the live server (for ``farm status`` and
the dashboard); it is removed when the run ends.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import psutil
from rich.console import Console
from rich.live import Live
from rich.table import Table

from farm.broker.celery_app import make_celery, publish_jobs
from farm.broker.connection import parse_redis_url
from farm.broker.embedded_redis import EmbeddedRedis
from farm.errors import FarmError, SettingsError
from farm.scheduler.ledger import JobRecord, JobState, Ledger, RunSummary
from farm.scheduler.maintenance import Maintenance
from farm.scheduler.plan import RunSettings
from farm.scheduler.submit import SubmitResult, submit_run
from farm.settings import FarmSettings
from farm.util.child_process import child_preexec

REDIS_INFO = "redis.json"


def farm_dir(output_root: Path) -> Path:
    return Path(output_root) / ".farm"


def read_redis_info(output_root: Path) -> dict[str, object] | None:
    """How to reach a running local run's Redis, or None if no run is live there."""
    path = farm_dir(output_root) / REDIS_INFO
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    pid = info.get("owner_pid")
    if not isinstance(pid, int) or not psutil.pid_exists(pid):
        return None
    return info


@dataclass
class LocalRunReport:
    run: RunSettings
    submit: SubmitResult
    summary: RunSummary
    failed: list[JobRecord] = field(default_factory=list)
    elapsed_s: float = 0.0
    interrupted: bool = False

    @property
    def ok(self) -> bool:
        return not self.interrupted and self.summary.by_state.get(JobState.FAILED.value, 0) == 0


@dataclass
class LocalWorker:
    name: str
    proc: subprocess.Popen[bytes]
    log_path: Path

    @property
    def pgid(self) -> int:
        return self.proc.pid


def worker_command(url: str, name: str, *, device: str, gpu: int | None, threads: int) -> list[str]:
    """The ``farm worker`` command line for one local worker."""
    cmd = [
        sys.executable,
        "-m",
        "farm.worker",  # = `farm worker`, without importing the whole CLI
        "--redis",
        url,
        "--name",
        name,
        "--device",
        device,
        "--threads",
        str(threads),
    ]
    if gpu is not None:
        cmd += ["--gpu", str(gpu)]
    return cmd


def start_local_worker(
    url: str,
    name: str,
    settings: FarmSettings,
    log_dir: Path,
    *,
    device: str = "cpu",
    gpu: int | None = None,
    threads: int = 0,
) -> LocalWorker:
    """One ``farm worker`` process in a process group of its own (so it can be stopped,
    or killed as a lost machine would be, as one unit); it dies with its owner."""
    log_dir.mkdir(parents=True, exist_ok=True)
    log_path = log_dir / f"{name}.log"
    env = {**os.environ, **settings.as_env(), "PYTHONUNBUFFERED": "1"}
    env.pop("FARM_REDIS_URL", None)  # --redis is the one source
    with log_path.open("ab") as log:
        proc = subprocess.Popen(
            worker_command(url, name, device=device, gpu=gpu, threads=threads),
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            preexec_fn=child_preexec(new_session=True, death_signal=signal.SIGTERM),
        )
    return LocalWorker(name, proc, log_path)


def stop_local_worker(w: LocalWorker, *, timeout_s: float = 90.0) -> None:
    """SIGTERM (the worker hands its job back), then SIGKILL of its group if stuck."""
    if w.proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(w.proc.pid, signal.SIGTERM)
    with contextlib.suppress(subprocess.TimeoutExpired):
        w.proc.wait(timeout=timeout_s)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(w.pgid, signal.SIGKILL)  # whatever is left of its group
    w.proc.wait()


# -- progress ----------------------------------------------------------------------------


def _progress_table(ledger: Ledger, run: str, started: float) -> Table:
    s = ledger.summary(run)
    t = Table(title=f"run {run}: {s.terminal}/{s.total} done, {time.monotonic() - started:.0f} s")
    for col in ("queued", "running", "succeeded", "failed", "excluded"):
        t.add_column(col, justify="right")
    t.add_row(
        *(
            str(s.by_state.get(c, 0))
            for c in ("queued", "running", "succeeded", "failed", "excluded")
        )
    )
    running = ledger.jobs(ledger.list_jobs(run, JobState.RUNNING, limit=8))
    if running:
        sub = Table(show_header=True, box=None)
        sub.add_column("running job")
        sub.add_column("frames", justify="right")
        sub.add_column("worker")
        for j in running:
            sub.add_row(j.video, f"{j.frames_done}/{j.frames_expected or '?'}", j.owner or "")
        t.add_section()
        t.add_row(sub)
    return t


def summary_table(summary: RunSummary) -> Table:
    t = Table(title=f"run {summary.run}: {summary.total} jobs")
    t.add_column("split/sequence", no_wrap=True, min_width=24)
    states = [s.value for s in JobState]
    for st in states:
        t.add_column(st, justify="right")
    for group in sorted(summary.by_sequence):
        row = summary.by_sequence[group]
        t.add_row(group, *(str(row.get(st, 0) or "") for st in states))
    t.add_section()
    t.add_row("total", *(str(summary.by_state.get(st, 0)) for st in states))
    return t


# -- the run -----------------------------------------------------------------------------


def run_local(
    run: RunSettings,
    *,
    workers: int = 1,
    settings: FarmSettings | None = None,
    device: str = "cpu",
    gpu: int | None = None,
    threads: int = 0,
    console: Console | None = None,
    show_progress: bool = True,
    on_started: Callable[[Ledger, list[LocalWorker]], None] | None = None,
    poll_s: float = 1.0,
) -> LocalRunReport:
    """Run ``run`` to the end on this machine and report; see the module docstring.

    ``on_started`` is called once the workers are up (tests use it to interfere).
    """
    if workers < 1:
        raise SettingsError(f"--workers must be at least 1, got {workers}")
    console = console or Console()
    settings = settings or FarmSettings()
    if not isinstance(run.output_root, Path):
        raise SettingsError(
            f"--out {run.output_root}: a local run keeps its ledger (an embedded Redis) under"
            " its output root, so it needs a path; for an object store, use `farm submit`"
            " and `farm worker`"
        )
    out = Path(run.output_root)
    fdir = farm_dir(out)
    fdir.mkdir(parents=True, exist_ok=True)
    live = read_redis_info(out)
    if live is not None:
        raise SettingsError(
            f"another local run is using {out} (owner pid {live.get('owner_pid')}); wait for it"
            " or choose another --out"
        )
    server = EmbeddedRedis(fdir / "redis")
    server.start()
    info_path = fdir / REDIS_INFO
    started = time.monotonic()
    local_workers: list[LocalWorker] = []
    stop = threading.Event()
    maint_thread: threading.Thread | None = None
    interrupted = False
    try:
        server.write_info(info_path, owner_pid=os.getpid(), run=run.name)
        target = parse_redis_url(server.url)
        ledger = Ledger(target.client(), settings)
        app = make_celery(target, settings)

        def publish(ids: list[str]) -> None:
            publish_jobs(app, ids, settings.queue)

        result = submit_run(ledger, run, publish)
        if result.bad_sequences:
            for split, seq, why in result.bad_sequences:
                console.print(
                    f"[yellow]unreadable sequence {split}/{seq}: its job will fail: {why}"
                )
        console.print(
            f"run {run.name}: {result.planned} jobs planned over {result.tracks} subject tracks"
            f" in {result.sequences} sequences; {len(result.added)} new"
            + ("" if result.new_run else " (resumed)")
        )
        maint = Maintenance(ledger, publish, settings)
        maint.start()
        maint_thread = threading.Thread(
            target=maint.loop, args=(stop,), daemon=True, name="maintenance"
        )
        maint_thread.start()
        for i in range(workers):
            local_workers.append(
                start_local_worker(
                    server.url,
                    f"local-{i + 1}",
                    settings,
                    fdir / "logs" / "workers",
                    device=device,
                    gpu=gpu,
                    threads=threads,
                )
            )
        if on_started is not None:
            on_started(ledger, local_workers)

        def finished() -> bool:
            return ledger.summary(run.name).done

        def check_workers() -> None:
            dead = [w for w in local_workers if w.proc.poll() is not None]
            if dead and len(dead) == len(local_workers):
                tails = "\n".join(
                    f"--- {w.log_path}:\n"
                    + "\n".join(w.log_path.read_text(errors="replace").splitlines()[-15:])
                    for w in dead
                )
                raise FarmError(f"every local worker exited; their logs end with:\n{tails}")

        try:
            if show_progress and console.is_terminal:
                with Live(
                    _progress_table(ledger, run.name, started),
                    console=console,
                    refresh_per_second=2,
                ) as lv:
                    while not finished():
                        check_workers()
                        time.sleep(poll_s)
                        lv.update(_progress_table(ledger, run.name, started))
            else:
                last = ""
                while not finished():
                    check_workers()
                    time.sleep(poll_s)
                    s = ledger.summary(run.name)
                    line = f"{s.terminal}/{s.total} done " + " ".join(
                        f"{k}={v}" for k, v in s.by_state.items() if v
                    )
                    if show_progress and line != last:
                        console.print(line)
                        last = line
        except KeyboardInterrupt:
            interrupted = True
            console.print(
                "[yellow]interrupted: handing running jobs back; resume with the same command"
            )
        summary = ledger.summary(run.name)
        failed = ledger.jobs(ledger.list_jobs(run.name, JobState.FAILED, limit=10_000))
        return LocalRunReport(
            run=run,
            submit=result,
            summary=summary,
            failed=failed,
            elapsed_s=time.monotonic() - started,
            interrupted=interrupted,
        )
    finally:
        for w in local_workers:
            if w.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(w.proc.pid, signal.SIGTERM)
        for w in local_workers:
            stop_local_worker(w)
        stop.set()
        if maint_thread is not None:
            maint_thread.join(timeout=10)
        server.close()
        info_path.unlink(missing_ok=True)


def print_report(report: LocalRunReport, console: Console) -> None:
    console.print(summary_table(report.summary))
    for j in report.failed:
        console.print(
            f"[red]failed[/red] {j.id}: {j.failure_class}: "
            + (j.message.splitlines()[0] if j.message else "")
        )
    console.print(
        f"{report.summary.by_state.get('succeeded', 0)} videos in {report.run.output_root}"
        f" ({report.elapsed_s:.0f} s)"
    )
