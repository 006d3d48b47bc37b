"""The whole farm on one machine: ``farm run DATASET --smpl DIR --out OUT``.

Local mode is cluster mode in miniature, with the same parts: a real Redis server (the
embedded one, its data in ``OUT/.farm/redis`` with append-only persistence), the same
ledger, and N real ``farm worker`` processes. The process running :func:`run_local`
owns them all: it starts the server, plans and submits the run, starts the workers,
reaps and reconciles like any worker, reports progress until every job is terminal
(to a hook: ``farm run`` draws a bar on a terminal; without one, a line whenever the
counts change), then stops the workers and shuts the server down cleanly. A stopped
run is resumed by the same command: the server reloads its data, nothing is planned
twice, and jobs left running by the previous owner come back when their leases expire.

``OUT/.farm/redis.json`` says how to reach the live server (for ``farm status`` and
the dashboard); it is removed when the run ends.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import redis
from rich.console import Console
from rich.text import Text

from farm.broker.embedded_redis import EmbeddedRedis, EmbeddedRedisError, read_live_info
from farm.errors import FarmError, SettingsError
from farm.scheduler.connection import LedgerConnection, restart_local_server, serve_local_run
from farm.scheduler.ledger import JobRecord, JobState, Ledger, RunSummary
from farm.scheduler.maintenance import Maintenance
from farm.scheduler.plan import Plan, RunSettings, is_simulation, plan_run
from farm.scheduler.submit import SubmitResult, submit_run
from farm.settings import FarmSettings
from farm.storage.paths import farm_dir, local_workers_log_dir, redis_info_path
from farm.storage.roots import LocalRoot
from farm.util.child_process import child_preexec
from farm.util.crash_budget import CrashBudget
from farm.util.tables import Col, FitTable

log = logging.getLogger("farm.local")


def read_redis_info(output_root: Path) -> dict[str, object] | None:
    """How to reach a running local run's Redis, or None if no run is live there."""
    return read_live_info(redis_info_path(output_root))


@dataclass
class LocalRunReport:
    run: RunSettings
    submit: SubmitResult
    summary: RunSummary
    failed: list[JobRecord] = field(default_factory=list)
    elapsed_s: float = 0.0
    interrupted: bool = False
    #: Succeeded simulation jobs of a split run (their videos are the render jobs).
    simulations: int = 0

    @property
    def videos(self) -> int:
        """Videos made: the succeeded jobs that are not simulations."""
        return self.summary.by_state.get(JobState.SUCCEEDED.value, 0) - self.simulations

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


def worker_command(
    name: str,
    *,
    device: str,
    gpu: int | None,
    threads: int,
    work_dir: Path | None = None,
    stages: str = "all",
) -> list[str]:
    """The ``farm worker`` command line for one local worker (``work_dir``: its own
    scratch space instead of the run's, as a worker on another machine has). The Redis
    URL is not on it: it may hold a password, and every user can read a process's argv
    (``/proc/PID/cmdline``), so it travels in the environment (``FARM_REDIS_URL``)."""
    cmd = [
        sys.executable,
        "-m",
        "farm.worker",  # = `farm worker`, without importing the whole CLI
        "--name",
        name,
        "--device",
        device,
        "--threads",
        str(threads),
        "--stages",
        stages,
    ]
    if gpu is not None:
        cmd += ["--gpu", str(gpu)]
    if work_dir is not None:
        cmd += ["--work-dir", str(work_dir)]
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
    work_dir: Path | None = None,
    stages: str = "all",
) -> LocalWorker:
    """One ``farm worker`` process in a process group of its own (so it can be stopped,
    or killed as a lost machine would be, as one unit); it dies with its owner.
    ``stages``: the jobs it takes (``farm worker --stages``)."""
    log_dir.mkdir(parents=True, exist_ok=True)
    log_path = log_dir / f"{name}.log"
    env = {**os.environ, **settings.as_env(), "PYTHONUNBUFFERED": "1", "FARM_REDIS_URL": url}
    with log_path.open("ab") as log:
        proc = subprocess.Popen(
            worker_command(
                name, device=device, gpu=gpu, threads=threads, work_dir=work_dir, stages=stages
            ),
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

#: What :func:`run_local` calls at each poll while it waits for the run to end: the
#: run's counts and the jobs running now (at most :data:`RUNNING_SHOWN`). The command
#: line draws it (``farm.cli.progress``); this layer knows nothing of how.
ProgressHook = Callable[[RunSummary, list[JobRecord]], None]
RUNNING_SHOWN = 8


def progress_line(s: RunSummary) -> str:
    """The progress line without a hook: finished of all jobs, and the states."""
    return f"{s.terminal}/{s.total} done " + " ".join(
        f"{k}={v}" for k, v in s.by_state.items() if v
    )


#: The state columns' short headers at a narrow width (their legend under the table).
_STATE_SHORT = {"planned": "plan", "queued": "q", "running": "run", "succeeded": "ok"}


def summary_table(summary: RunSummary) -> FitTable:
    """Jobs by state per split/sequence and in total; whole names at any width."""
    states = [s.value for s in JobState]
    cols = [
        Col("split/sequence", kind="name"),
        *(Col(st, _STATE_SHORT.get(st, st[:4])) for st in states),
    ]
    rows: list[list[str | Text]] = []
    for group in sorted(summary.by_sequence):
        row = summary.by_sequence[group]
        rows.append([group, *(str(row.get(st, 0) or "") for st in states)])
    t = FitTable(f"run {summary.run}: {summary.total} jobs", cols, rows)
    t.add_total(["total", *(str(summary.by_state.get(st, 0)) for st in states)])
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
    progress: ProgressHook | None = None,
    on_started: Callable[[Ledger, list[LocalWorker]], None] | None = None,
    poll_s: float = 1.0,
) -> LocalRunReport:
    """Run ``run`` to the end on this machine and report; see the module docstring.

    While it waits, ``progress`` is called at each poll (``farm run``'s bar); without
    it, a :func:`progress_line` is printed whenever the counts change, unless
    ``show_progress`` is off. ``on_started`` is called once the workers are up (tests
    use it to interfere).
    """
    if workers < 1:
        raise SettingsError(f"--workers must be at least 1, got {workers}")
    console = console or Console()
    settings = settings or FarmSettings()
    _local_output_root(run)  # an object store is refused before the dataset is read
    # Planned before anything is written under OUT: input that cannot be used (a missing
    # SMPL model, sequences that are not there) leaves no ledger behind.
    plan = plan_run(run)
    out, fdir = _claim_output_root(run)
    # Started and recorded in redis.json under the output root's lock; a dashboard
    # left open on the ended run hands its server over, another live run is refused.
    server, taken = serve_local_run(out, run.name)
    if taken is not None:
        console.print(
            f"{taken} was serving this run's ledger: its server is stopped and this run"
            " serves it now (on the same socket, so it goes on reading it)"
        )
    farm = _LocalFarm(server, redis_info_path(out), out, run.name)
    started = time.monotonic()
    try:
        conn = LedgerConnection.for_service(server.url, settings, str(farm.info_path))
        ledger = conn.ledger
        result = _submit(ledger, run, conn.publisher, console, plan=plan)
        farm.start_maintenance(ledger, conn.publisher, settings)
        farm.start_workers(
            workers, settings, local_workers_log_dir(out), device=device, gpu=gpu, threads=threads
        )
        if on_started is not None:
            on_started(ledger, farm.workers)
        if progress is None and show_progress:
            progress = _line_printer(console)
        interrupted = _wait_for_end(ledger, run.name, farm, console, progress, poll_s)
        if interrupted:  # the report counts the jobs after the workers handed them back
            farm.stop_workers()
        return _report(ledger, run, result, started, interrupted)
    finally:
        farm.shut_down()


def _claim_output_root(run: RunSettings) -> tuple[Path, Path]:
    """The run's output root and its farm dir, refused unless it is a path (the ledger
    lives there). Whether another process serves its ledger is for
    :func:`~farm.scheduler.connection.serve_local_run` to settle, under the lock."""
    out = _local_output_root(run)
    fdir = farm_dir(out)
    fdir.mkdir(parents=True, exist_ok=True)
    return out, fdir


def _local_output_root(run: RunSettings) -> Path:
    """The run's output root, refused unless it is a path."""
    if not isinstance(run.output_root, Path):
        raise SettingsError(
            f"--out {run.output_root}: a local run keeps its ledger (an embedded Redis) under"
            " its output root, so it needs a path; for an object store, use `farm submit`"
            " and `farm worker`"
        )
    return Path(run.output_root)


@dataclass
class _LocalFarm:
    """What :func:`run_local` starts and must stop again however it ends. Workers are
    added as each one starts, so a failure half-way stops those already up."""

    server: EmbeddedRedis
    info_path: Path  # how to reach the live server; removed at the end
    out: Path
    run: str
    workers: list[LocalWorker] = field(default_factory=list)
    server_deaths: CrashBudget = field(default_factory=CrashBudget)
    stop: threading.Event = field(default_factory=threading.Event)
    maint_thread: threading.Thread | None = None

    def start_maintenance(
        self, ledger: Ledger, publish: Callable[[list[str]], None], settings: FarmSettings
    ) -> None:
        """Reaping and reconciliation, as every worker does, in a thread until ``stop``."""
        maint = Maintenance(ledger, publish, settings)
        maint.start()
        self.maint_thread = threading.Thread(
            target=maint.loop, args=(self.stop,), daemon=True, name="maintenance"
        )
        self.maint_thread.start()

    def start_workers(
        self,
        count: int,
        settings: FarmSettings,
        log_dir: Path,
        *,
        device: str,
        gpu: int | None,
        threads: int,
    ) -> None:
        """``local-1`` to ``local-<count>``, each kept here as soon as it runs."""
        for i in range(count):
            self.workers.append(
                start_local_worker(
                    self.server.url,
                    f"local-{i + 1}",
                    settings,
                    log_dir,
                    device=device,
                    gpu=gpu,
                    threads=threads,
                )
            )

    def keep_server_up(self, console: Console) -> None:
        """The run's embedded Redis died on its own (killed, out of memory): start it
        again on its data (append-only file: the ledger as it was) and the same socket,
        after a back-off; its workers ride the outage out and reconnect. Too many deaths
        in a row end the run with the server's log (:class:`CrashBudget`)."""
        if self.server.running:
            return
        proc = self.server.proc
        why = f"exited (status {proc.returncode if proc is not None else None})"
        while True:  # a restart that fails counts as one more death
            delay = self.server_deaths.death()
            if delay is None:
                raise FarmError(
                    f"the run's Redis {why}, {self.server_deaths.total} times within"
                    f" {self.server_deaths.window_s:.0f} s; giving up. Its log"
                    f" ({self.server.data_dir / 'redis.log'}) ends with:\n"
                    f"{self.server.log_tail()}"
                )
            console.print(
                f"[yellow]the run's Redis {why}; restarting it on its data in"
                f" {delay:.0f} s (the workers wait for it)"
            )
            time.sleep(delay)
            try:
                restart_local_server(self.out, self.server, self.run)
            except (EmbeddedRedisError, OSError) as exc:  # OSError: its config or redis.json
                why = f"could not be restarted ({exc})"
                continue
            console.print("the run's Redis is back; the run goes on")
            return

    def stop_workers(self) -> None:
        """Every worker is signalled before any is waited for, so they hand their jobs
        back in parallel. A Ctrl-C meanwhile kills what is left of them at once (their
        jobs come back when their leases expire)."""
        try:
            for w in self.workers:
                if w.proc.poll() is None:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(w.proc.pid, signal.SIGTERM)
            for w in self.workers:
                stop_local_worker(w)
        except KeyboardInterrupt:
            for w in self.workers:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(w.pgid, signal.SIGKILL)
                w.proc.wait()

    def shut_down(self) -> None:
        """The workers stop (:meth:`stop_workers`), then the maintenance thread and the
        server."""
        self.stop_workers()
        self.stop.set()
        if self.maint_thread is not None:
            self.maint_thread.join(timeout=10)
        self.server.close()
        self.info_path.unlink(missing_ok=True)


def _submit(
    ledger: Ledger,
    run: RunSettings,
    publish: Callable[[list[str]], None],
    console: Console,
    *,
    plan: Plan | None = None,
) -> SubmitResult:
    """Submit the run's plan (a resumed run adds only what is new) and say so."""
    out = run.output_root
    output = LocalRoot(out) if isinstance(out, Path) else None
    result = submit_run(ledger, run, publish, plan=plan, output=output)
    if result.relocated:
        console.print(f"run {run.name}: {result.relocated}")
    if result.bad_sequences:
        for split, seq, why in result.bad_sequences:
            console.print(f"[yellow]unreadable sequence {split}/{seq}: its job will fail: {why}")
    console.print(
        f"run {run.name}: {result.planned} jobs planned over {result.tracks} subject tracks"
        f" in {result.sequences} sequences; {len(result.added)} new"
        + ("" if result.new_run else " (resumed)")
    )
    return result


def _wait_for_end(
    ledger: Ledger,
    run: str,
    farm: _LocalFarm,
    console: Console,
    progress: ProgressHook | None,
    poll_s: float,
) -> bool:
    """Wait until every job of the run is terminal, telling ``progress`` at each poll,
    and keep the run's Redis up (:meth:`_LocalFarm.keep_server_up`); True when Ctrl-C
    cut it short (the workers then hand their jobs back as they are stopped)."""
    try:
        while True:
            farm.keep_server_up(console)
            try:
                s = ledger.summary(run)
                if progress is not None:
                    listed = ledger.list_jobs(run, JobState.RUNNING, limit=RUNNING_SHOWN)
                    progress(s, ledger.jobs(listed))
            except redis.RedisError as exc:
                if farm.server.running:  # up, but not answering (loading its data)
                    log.warning("the run's Redis does not answer (%s); waiting", exc)
                _check_workers(farm.workers)  # workers ride an outage out: all gone is final
                time.sleep(poll_s)
                continue
            if s.done:
                return False
            _check_workers(farm.workers)
            time.sleep(poll_s)
    except KeyboardInterrupt:
        console.print(
            "[yellow]stopping: the workers hand their running jobs back (Ctrl-C again to"
            " kill them); resume with the same command"
        )
        console.file.flush()
        return True


def _line_printer(console: Console) -> ProgressHook:
    """The hook of a run without one: its :func:`progress_line`, when it changed."""
    last = ""

    def hook(summary: RunSummary, running: list[JobRecord]) -> None:
        nonlocal last
        line = progress_line(summary)
        if line != last:
            console.print(line, markup=False, highlight=False, soft_wrap=True)
            last = line

    return hook


def _check_workers(workers: list[LocalWorker]) -> None:
    """Fail the run once every worker has exited: nothing would ever finish its jobs."""
    dead = [w for w in workers if w.proc.poll() is not None]
    if dead and len(dead) == len(workers):
        tails = "\n".join(
            f"--- {w.log_path}:\n"
            + "\n".join(w.log_path.read_text(errors="replace").splitlines()[-15:])
            for w in dead
        )
        raise FarmError(f"every local worker exited; their logs end with:\n{tails}")


def _report(
    ledger: Ledger, run: RunSettings, submit: SubmitResult, started: float, interrupted: bool
) -> LocalRunReport:
    summary = ledger.summary(run.name)
    failed = ledger.jobs(ledger.list_jobs(run.name, JobState.FAILED, limit=10_000))
    done = ledger.list_jobs(run.name, JobState.SUCCEEDED, limit=10_000_000)
    return LocalRunReport(
        run=run,
        submit=submit,
        summary=summary,
        failed=failed,
        simulations=sum(1 for i in done if is_simulation(i)),
        elapsed_s=time.monotonic() - started,
        interrupted=interrupted,
    )


def print_report(report: LocalRunReport, console: Console) -> None:
    console.print(summary_table(report.summary))
    for j in report.failed:
        console.print(
            f"[red]failed[/red] {j.id}: {j.failure_class}: "
            + (j.message.splitlines()[0] if j.message else "")
        )
    sims = f" from {report.simulations} simulations" if report.simulations else ""
    console.print(
        f"{report.videos} videos{sims} in {report.run.output_root} ({report.elapsed_s:.0f} s)"
    )
