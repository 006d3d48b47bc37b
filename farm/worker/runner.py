"""``farm worker``: one Celery worker process, plus the farm's housekeeping beside it
(registry heartbeat, reaper, reconciliation, the device probe, the watch on its
consumer, signal handling; ARCHITECTURE.md, "A worker's processes").
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import logging
import os
import platform
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType

import psutil
import redis
from redis.backoff import NoBackoff
from redis.retry import Retry

from farm.broker.celery_app import broker_message_count, worker_queues
from farm.broker.connection import RedisTarget
from farm.contract import thread_cap_env
from farm.scheduler.connection import LedgerConnection
from farm.scheduler.ledger import JobState, Ledger, WorkerCommand, WorkerControl
from farm.scheduler.maintenance import Maintenance
from farm.settings import FarmSettings, WorkerSettings
from farm.util.child_process import child_preexec
from farm.util.crash_budget import CrashBudget
from farm.worker.device_probe import DeviceProbeFailed, ProbeResult, probe_device

log = logging.getLogger("farm.worker")

# How often the worker's registry entry (and the heartbeat file) is refreshed.
_REGISTRY_BEAT_S = 5.0
# How long a cold shutdown may take before the worker's tree is killed.
_COLD_SHUTDOWN_S = 15
#: The first word of the health file (FARM_HEARTBEAT_FILE, docker/farm-healthcheck.sh):
#: ready to take work, or alive but cut off from the ledger (Redis unreachable).
HEALTH_OK = "ok"
HEALTH_DEGRADED = "degraded"


def default_worker_name(device: str, gpu: int | None) -> str:
    dev = device if gpu is None else f"{device}{gpu}"
    return f"{socket.gethostname()}-{dev}-{os.getpid()}"


def check_redis(url: str) -> redis.Redis:
    """Connect and ping, turning auth and connection errors into one clear message."""
    conn = LedgerConnection.for_service(url, FarmSettings(), "--redis")
    conn.check()
    return conn.client


def _signal_tree(root_pid: int, sig: int) -> None:
    """``sig`` to a process and its descendants in the same session (Blender runs in a
    session of its own and is stopped by its task, not by us)."""
    try:
        root = psutil.Process(root_pid)
        procs = [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return
    my_sid = os.getsid(0)
    for p in procs:
        try:
            if os.getsid(p.pid) == my_sid:
                p.send_signal(sig)
        except (psutil.NoSuchProcess, ProcessLookupError):
            pass


def run_worker(
    url: str,
    *,
    worker: WorkerSettings,
    settings: FarmSettings,
    concurrency: int = 1,
    loglevel: str = "INFO",
) -> int:
    """Run a worker until it is told to stop; returns Celery's exit status."""
    settings = settings.model_copy(update={"redis_url": url})
    # --threads caps every Blender process this worker starts (the probe, the jobs,
    # through Celery's pool), the cloth solver's threads included, not Cycles' alone.
    os.environ.update(thread_cap_env(worker.threads))
    conn = LedgerConnection.for_service(url, settings, "--redis")
    conn.check()
    probe = _probe(worker, settings)
    ledger = conn.ledger
    maint = Maintenance(ledger, conn.publisher, settings)
    _register(ledger, worker, settings, concurrency, probe)
    maint.start()

    def start() -> subprocess.Popen[bytes]:
        return _start_celery(url, worker, settings, concurrency, loglevel)

    supervisor = _Supervisor(start, worker, settings, ledger, maint)
    signal.signal(signal.SIGTERM, supervisor.on_signal)
    signal.signal(signal.SIGINT, supervisor.on_signal)
    try:
        supervisor.run()
    finally:
        _stop_celery(supervisor.proc, settings.shutdown_grace_s)
        _unregister(conn.target, settings, worker.name)
    return supervisor.proc.returncode


def _probe(worker: WorkerSettings, settings: FarmSettings) -> ProbeResult | None:
    """Render a tiny frame on the worker's device; raise if it cannot (the worker then
    exits with the reason). None when probing is turned off (FARM_DEVICE_PROBE=0)."""
    if not settings.device_probe:
        return None
    result = probe_device(worker.device, worker.gpu, worker.threads)
    if not result.ok:
        raise DeviceProbeFailed(result)
    log.info("%s: device probe passed: %s in %.1f s", worker.name, result.device, result.seconds)
    return result


def _farm_version() -> str:
    try:
        return importlib.metadata.version("blanketgen-farm")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _stdout_file() -> str:
    """The file this process's stdout goes to ('' for a terminal, pipe or socket): where
    the worker's own log is, for `farm logs --worker` (a local run's workers, Slurm)."""
    try:
        target = os.readlink("/proc/self/fd/1")
    except OSError:
        return ""
    return target if target.startswith("/") and os.path.isfile(target) else ""


def _register(
    ledger: Ledger,
    worker: WorkerSettings,
    settings: FarmSettings,
    concurrency: int,
    probe: ProbeResult | None = None,
) -> None:
    """The worker's entry in the ledger's registry: where it runs and what it renders on,
    for operators (the registry is informational; leases decide who owns a job)."""
    ledger.register_worker(
        worker.name,
        {
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "device": worker.device,
            "gpu": "" if worker.gpu is None else worker.gpu,
            "concurrency": concurrency,
            "queue": settings.queue,
            "stages": worker.stages,
            "blender_session": int(worker.blender_session),
            "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES", ""),
            "log": _stdout_file(),
            "probe": "" if probe is None else f"{probe.device} ({probe.seconds:.1f} s)",
            "version_farm": _farm_version(),
            "version_blender": "" if probe is None else (probe.blender or ""),
            "version_python": platform.python_version(),
            "jobs_done": 0,
            "jobs_failed": 0,
            "frames_written": 0,
            "tasks_seen": 0,
            "consumer_restarts": 0,
        },
    )


def _celery_command(
    worker: WorkerSettings, settings: FarmSettings, concurrency: int, loglevel: str
) -> list[str]:
    """Celery's worker command line: one message at a time per pool child (no prefetch),
    and none of Celery's own cluster chatter (the ledger keeps the farm's state)."""
    return [
        sys.executable,
        "-m",
        "celery",
        "-A",
        "farm.broker.celery_app",
        "worker",
        "--pool",
        "prefork",
        "--concurrency",
        str(concurrency),
        "--prefetch-multiplier",
        "1",
        "--hostname",
        f"{worker.name}@%h",
        "--queues",
        ",".join(worker_queues(settings.queue, worker.stages)),
        "--without-gossip",
        "--without-mingle",
        "--without-heartbeat",
        "--loglevel",
        loglevel,
    ]


def _start_celery(
    url: str, worker: WorkerSettings, settings: FarmSettings, concurrency: int, loglevel: str
) -> subprocess.Popen[bytes]:
    """Celery's main process, in our process group (one ``kill -<pgid>`` takes the whole
    worker down) and told to stop when we die; its pool children read their settings
    from the environment."""
    env = {
        **os.environ,
        **settings.as_env(),
        **worker.as_env(),
        "FARM_REDIS_URL": url,  # in the environment, not argv: `ps` shows argv to everyone
        "PYTHONUNBUFFERED": "1",
    }
    return subprocess.Popen(
        _celery_command(worker, settings, concurrency, loglevel),
        env=env,
        preexec_fn=child_preexec(new_session=False, death_signal=signal.SIGTERM),
    )


class _Supervisor:
    """The parent's side of a running worker: housekeeping while Celery runs; after
    SIGTERM or SIGINT, a hand-back that is bounded (warm shutdown, then cold, then
    SIGKILL), so that a task stuck on, say, a Redis that is gone cannot keep the worker
    from stopping."""

    def __init__(
        self,
        start: Callable[[], subprocess.Popen[bytes]],
        worker: WorkerSettings,
        settings: FarmSettings,
        ledger: Ledger,
        maint: Maintenance,
    ):
        self.start = start
        self.proc = start()
        self.worker = worker
        self.settings = settings
        self.ledger = ledger
        self.maint = maint
        self.heartbeat_file = Path(settings.heartbeat_file) if settings.heartbeat_file else None
        self.redis_lost_since: float | None = None  # wall clock, for the health file
        self.stopping_since: float | None = None
        self.last_beat = 0.0
        self.escalated = 0  # 0: warm shutdown asked; 1: cold shutdown; 2: killed
        self.watch = ConsumerWatch(settings.consumer_stuck_s)
        self.restarts = 0
        self.crashes = CrashBudget()
        self.celery_tree: list[psutil.Process] = []  # the pool, should its parent die
        started = ledger.worker_fields(worker.name).get("started_at", "")
        # Compared with the operator's requests, stamped with Redis TIME: never this
        # host's clock (where the registry has no start time, the ledger's time now).
        self.started_ms = int(started) if started.isdigit() else ledger.now_ms()
        self.resumed_ms = 0  # the last operator's resume acted on (its ``at``)

    def on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.begin_stop(signal.Signals(signum).name)

    def begin_stop(self, why: str) -> None:
        """Hand the current job back and exit: SIGTERM to Celery's tree, whose tasks
        release their jobs (warm shutdown), escalated if it hangs (:meth:`_escalate`)."""
        if self.stopping_since is not None:
            return
        self.stopping_since = time.monotonic()
        log.warning("%s: stopping (%s): handing the current job back", self.worker.name, why)
        _signal_tree(self.proc.pid, signal.SIGTERM)

    def run(self) -> None:
        """Until Celery's main process exits when told to (or too often on its own:
        :meth:`_after_death`)."""
        while True:
            while self.proc.poll() is None:
                since = self.stopping_since
                if since is None:
                    self._housekeeping()
                else:
                    self._escalate(time.monotonic() - since)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.proc.wait(timeout=1.0)
            if self.stopping_since is not None or not self._after_death():
                return

    def _after_death(self) -> bool:
        """Celery's main process exited although nobody asked it to: stop what is left
        of its pool (a task there hands its job back on SIGTERM), wait the back-off and
        start a new one. False: deaths came too fast (:class:`CrashBudget`), or a stop
        was asked meanwhile; the worker exits with Celery's status."""
        rc = self.proc.returncode
        self._stop_orphans()
        delay = self.crashes.death()
        if delay is None:
            log.error(
                "%s: Celery's main process died (status %s) %d times within %.0f s: giving up",
                self.worker.name, rc, self.crashes.max_deaths + 1, self.crashes.window_s,
            )  # fmt: skip
            return False
        log.error(
            "%s: Celery's main process died (status %s); starting a new one in %.0f s"
            " (death %d)",
            self.worker.name, rc, delay, self.crashes.total,
        )  # fmt: skip
        deadline = time.monotonic() + delay
        while time.monotonic() < deadline:
            if self.stopping_since is not None:
                return False
            time.sleep(0.2)
        self.proc = self.start()
        self.watch.reset()
        with contextlib.suppress(redis.RedisError):
            self.ledger.set_worker_fields(
                self.worker.name, celery_deaths=self.crashes.total, celery_pid=self.proc.pid
            )
        return True

    def _remember_celery_tree(self) -> None:
        """Note Celery's process tree; a list read after Celery died (its pool already
        handed to init: none) does not replace the one read while it lived."""
        with contextlib.suppress(psutil.Error):
            tree = psutil.Process(self.proc.pid).children(recursive=True)
            if self.proc.poll() is None:
                self.celery_tree = tree

    def _stop_orphans(self) -> None:
        """The pool processes of a Celery that died: SIGTERM (a running task hands its
        job back and kills its Blender), then SIGKILL after the grace period."""
        alive = [p for p in self.celery_tree if _still_running(p)]
        for p in alive:
            with contextlib.suppress(psutil.Error):
                p.terminate()
        _, stuck = psutil.wait_procs(alive, timeout=min(self.settings.shutdown_grace_s, 30.0))
        for p in stuck:
            with contextlib.suppress(psutil.Error):
                p.kill()
        self.celery_tree = []

    def _housekeeping(self) -> None:
        """Reaping and reconciliation, and the registry's heartbeat; a Redis that is away
        is waited out (the worker keeps running, and its health file says so). Celery's
        process tree is noted on every pass, Redis or not: should Celery die during an
        outage, its pool (children recycled since included) is still known and stopped."""
        self._remember_celery_tree()
        try:
            self.maint.tick()
            now = time.monotonic()
            # At least as often as a job's heartbeat: a worker counts as alive while its
            # entry is younger than a lease, so a beat slower than that (short test
            # leases) would make a healthy worker look silent now and then.
            if now - self.last_beat >= min(_REGISTRY_BEAT_S, self.settings.heartbeat_interval_s):
                self.last_beat = now
                if self._consumer_stuck():
                    self._restart_consumer()
                    return  # healthy again only once the new consumer takes work
                self.ledger.worker_heartbeat(self.worker.name, celery_pid=self.proc.pid)
                self._obey_operator()
                self.redis_lost_since = None
                self._write_health(HEALTH_OK, "ledger heartbeat written")
        except redis.RedisError as exc:
            log.warning("%s: Redis unavailable (%s); still trying", self.worker.name, exc)
            if self.redis_lost_since is None:
                self.redis_lost_since = time.time()
            # Still alive: a render in progress goes on through an outage (its lease is
            # held for it: reap.lua), so liveness must pass; readiness must not.
            since = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self.redis_lost_since))
            what = (
                "redis-unreachable"
                if isinstance(exc, redis.ConnectionError | redis.TimeoutError)
                else "redis-error"  # answering, but refusing (a full Redis: OOM)
            )
            self._write_health(HEALTH_DEGRADED, f"{what} since {since}: {exc}")

    def _obey_operator(self) -> None:
        """The operator's command in this worker's control key (``farm workers``), read
        at each beat; what it did is noted in its own registry entry (``state`` and
        ``control_*``: the control key is the operator's, read-only to a worker). The
        pool processes read the key too, before each claim (:mod:`farm.worker.gate`)."""
        ctl = self.ledger.worker_control(self.worker.name)
        if ctl is None:
            return
        state = self.ledger.worker_fields(self.worker.name).get("state", "")
        if ctl.command is WorkerCommand.STOP and ctl.at_ms >= self.started_ms:
            self._note_state(ctl, "stopping", f"stop asked by {ctl.by}")
            self.begin_stop(f"farm workers stop, by {ctl.by}")
        elif ctl.command is WorkerCommand.DRAIN and state not in ("draining", "quarantined"):
            log.warning("%s: drained by %s: claiming no more jobs", self.worker.name, ctl.by)
            self._note_state(ctl, "draining", f"drain asked by {ctl.by}")
        elif ctl.command is WorkerCommand.RESUME and ctl.at_ms > self.resumed_ms:
            self.resumed_ms = ctl.at_ms
            if state == "quarantined":
                self._probe_again(ctl)
            elif state == "draining":
                log.warning("%s: resumed by %s: claiming again", self.worker.name, ctl.by)
                self._note_state(ctl, "", "")
            else:
                self._note_state(ctl, state, None)

    def _note_state(
        self, ctl: WorkerControl, state: str, reason: str | None, **more: object
    ) -> None:
        """The worker's state and its acknowledgement of ``ctl`` in its registry entry
        (``reason`` None: the state's reason is left as it is)."""
        fields: dict[str, object] = {
            "control_command": ctl.command.value,
            "control_by": ctl.by,
            "control_at": ctl.at_ms,
            "control_done_at": self.ledger.now_ms(),
            **more,
        }
        if reason is not None:
            since = self.ledger.now_ms() if state else ""
            fields.update(state=state, state_reason=reason, state_since=since)
        self.ledger.set_worker_fields(self.worker.name, **fields)

    def _probe_again(self, ctl: WorkerControl) -> None:
        """A quarantined worker that an operator resumed takes jobs again only once its
        device probe passes again (with probing off, on the operator's word)."""
        log.warning("%s: resumed by %s: probing the device again", self.worker.name, ctl.by)
        try:
            probe = _probe(self.worker, self.settings)
        except DeviceProbeFailed as exc:
            log.error("%s: still quarantined: %s", self.worker.name, exc)
            reason = f"resumed by {ctl.by}, but the device probe failed again: {exc}"
            self._note_state(ctl, "quarantined", reason[:500])
            return
        passed = "" if probe is None else f"{probe.device} ({probe.seconds:.1f} s)"
        self._note_state(
            ctl, "", "", probe_passed_at=self.ledger.now_ms(), probe=passed or "skipped"
        )

    def _write_health(self, state: str, detail: str) -> None:
        """The health file (FARM_HEARTBEAT_FILE): its age says this loop is alive
        (liveness), its first word whether the worker can take work (readiness): ``ok``,
        or ``degraded`` while the ledger is unreachable. Replaced whole (a probe never
        reads half a line), and a full or read-only disk never stops the worker."""
        if self.heartbeat_file is None:
            return
        line = f"{state} {detail}".replace("\n", " ")[:500] + "\n"
        tmp = self.heartbeat_file.with_name(f".{self.heartbeat_file.name}.{os.getpid()}.tmp")
        try:
            tmp.write_text(line)
            os.replace(tmp, self.heartbeat_file)
        except OSError as exc:
            log.warning("%s: cannot write %s: %s", self.worker.name, self.heartbeat_file, exc)

    def _consumer_stuck(self) -> bool:
        """Has this worker taken no message for too long while the queue holds some?"""
        fields = self.ledger.worker_fields(self.worker.name)
        held = ("paused", "quarantined", "draining", "stopping")
        busy = fields.get("state") in held or self._owns(fields.get("current_job") or "")
        own = worker_queues(self.settings.queue, self.worker.stages)
        waiting = broker_message_count(self.ledger.r, self.settings.queue, only=own) > 0
        return self.watch.update(
            busy=busy, queue_has_work=waiting, tasks_seen=fields.get("tasks_seen", "")
        )

    def _owns(self, job_id: str) -> bool:
        """Is this worker really running ``job_id``? The registry's current job can be
        stale: a task whose ledger calls failed could not clear it."""
        if not job_id:
            return False
        rec = self.ledger.job(job_id)
        return (
            rec is not None
            and rec.state is JobState.RUNNING
            and (rec.owner or "").startswith(f"{self.worker.name}:")
        )

    def _restart_consumer(self) -> None:
        """Replace Celery's main process (and its pool) with a fresh one."""
        self.restarts += 1
        log.error(
            "%s: the queue has had work for %.0f s and this idle worker took none: its"
            " Celery consumer is stuck; restarting it (restart %d)",
            self.worker.name,
            self.settings.consumer_stuck_s,
            self.restarts,
        )
        _stop_celery(self.proc, min(self.settings.shutdown_grace_s, 30.0))
        self.proc = self.start()
        self.watch.reset()
        self.ledger.set_worker_fields(
            self.worker.name, consumer_restarts=self.restarts, celery_pid=self.proc.pid
        )

    def _escalate(self, waited: float) -> None:
        """Cold shutdown once the grace period is over, SIGKILL if even that hangs."""
        grace = self.settings.shutdown_grace_s
        if self.escalated == 0 and waited > grace:
            log.error("%s: still busy after %.0f s: cold shutdown", self.worker.name, waited)
            _signal_tree(self.proc.pid, signal.SIGQUIT)
            self.escalated = 1
        elif self.escalated == 1 and waited > grace + _COLD_SHUTDOWN_S:
            _signal_tree(self.proc.pid, signal.SIGKILL)
            self.escalated = 2


def _stop_celery(proc: subprocess.Popen[bytes], grace_s: float) -> None:
    """Celery gone however the loop ended (an exception in it included)."""
    if proc.poll() is None:
        _signal_tree(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            _signal_tree(proc.pid, signal.SIGKILL)
            proc.wait()


def _unregister(target: RedisTarget, settings: FarmSettings, name: str) -> None:
    """One quick try: a worker whose Redis is gone should not wait to say goodbye."""
    quick = Ledger(target.client(retry=Retry(NoBackoff(), 0), socket_timeout=5), settings)
    with contextlib.suppress(redis.RedisError):
        quick.unregister_worker(name)


class ConsumerWatch:
    """Decides that a consumer is stuck: idle (no current job, not paused), the queue
    not empty, and no new message taken (the pool's ``tasks_seen`` counter unchanged),
    all of it continuously for ``stuck_after_s``. Anything else starts the clock over."""

    def __init__(self, stuck_after_s: float, clock: Callable[[], float] = time.monotonic):
        self.stuck_after_s = stuck_after_s
        self.clock = clock
        self.since: float | None = None
        self.tasks_seen: str | None = None

    def reset(self) -> None:
        self.since = None
        self.tasks_seen = None

    def update(self, *, busy: bool, queue_has_work: bool, tasks_seen: str) -> bool:
        if busy or not queue_has_work or tasks_seen != self.tasks_seen:
            self.tasks_seen = tasks_seen
            self.since = None if busy or not queue_has_work else self.clock()
            return False
        if self.since is None:
            self.since = self.clock()
        return self.clock() - self.since >= self.stuck_after_s


def _still_running(p: psutil.Process) -> bool:
    """Running and not a zombie: a zombie has exited, and waiting for it (not our child:
    its new parent reaps it) would only wait out the grace period."""
    try:
        return p.is_running() and p.status() != psutil.STATUS_ZOMBIE
    except psutil.Error:
        return False
