"""``farm worker``: one Celery worker process, plus the farm's housekeeping beside it.

The process tree of one worker::

    farm worker            this module: registry heartbeat, reaper, reconciliation,
     |                     signal handling
     +- celery worker      Celery's main process (prefork pool, concurrency 1)
         +- pool child     runs the task: ledger checks, heartbeat thread, promotion
             +- python -m blender_jobs   own session; dies with the pool child

The housekeeping lives in the parent rather than inside Celery's main process so that
no thread exists in the process Celery forks its pool children from, and so that one
``kill -KILL -<pgid>`` of the worker's process group takes the whole worker down the way
a lost machine would (Blender follows through its parent-death signal).

SIGTERM or SIGINT to ``farm worker`` is passed to Celery's main process (warm shutdown:
no new messages) and to the pool children, whose task then kills Blender, removes the
staging folder and hands the job back to the queue, so another worker starts it at once.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from types import FrameType

import psutil
import redis
from redis.backoff import NoBackoff
from redis.retry import Retry

from farm.broker.celery_app import make_celery, publish_jobs
from farm.broker.connection import parse_redis_url
from farm.scheduler.ledger import Ledger
from farm.scheduler.maintenance import Maintenance
from farm.settings import FarmSettings, WorkerSettings
from farm.util.child_process import child_preexec

log = logging.getLogger("farm.worker")


def default_worker_name(device: str, gpu: int | None) -> str:
    dev = device if gpu is None else f"{device}{gpu}"
    return f"{socket.gethostname()}-{dev}-{os.getpid()}"


def check_redis(url: str) -> redis.Redis:
    """Connect and ping, turning auth and connection errors into one clear message."""
    from farm.errors import SettingsError

    target = parse_redis_url(url)
    client = target.client()
    try:
        client.ping()
    except redis.AuthenticationError as exc:
        if not target.password:
            raise SettingsError(
                f"Redis at {target.display} needs a password (redis://:PASSWORD@host...): {exc}"
            ) from None
        raise SettingsError(f"Redis at {target.display} refused the credentials: {exc}") from None
    except redis.ResponseError as exc:
        if "NOAUTH" in str(exc):
            raise SettingsError(
                f"Redis at {target.display} needs a password (redis://:PASSWORD@host...)"
            ) from None
        raise
    except redis.ConnectionError as exc:
        raise SettingsError(f"cannot reach Redis at {target.display}: {exc}") from None
    return client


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
    client = check_redis(url)
    target = parse_redis_url(url)
    settings = settings.model_copy(update={"redis_url": url})
    ledger = Ledger(client, settings)
    app = make_celery(target, settings)

    def publish(ids: list[str]) -> None:
        publish_jobs(app, ids, settings.queue)

    maint = Maintenance(ledger, publish, settings)
    ledger.register_worker(
        worker.name,
        {
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "device": worker.device,
            "gpu": "" if worker.gpu is None else worker.gpu,
            "concurrency": concurrency,
            "queue": settings.queue,
            "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES", ""),
        },
    )
    maint.start()

    env = {
        **os.environ,
        **settings.as_env(),
        **worker.as_env(),
        "FARM_REDIS_URL": url,  # in the environment, not argv: `ps` shows argv to everyone
        "PYTHONUNBUFFERED": "1",
    }
    cmd = [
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
        settings.queue,
        "--without-gossip",
        "--without-mingle",
        "--without-heartbeat",
        "--loglevel",
        loglevel,
    ]
    proc = subprocess.Popen(
        cmd, env=env, preexec_fn=child_preexec(new_session=False, death_signal=signal.SIGTERM)
    )
    stopping: dict[str, float | None] = {"since": None}

    def on_signal(signum: int, frame: FrameType | None) -> None:
        if stopping["since"] is not None:
            return
        stopping["since"] = time.monotonic()
        log.warning(
            "%s: stopping (%s): handing the current job back",
            worker.name,
            signal.Signals(signum).name,
        )
        _signal_tree(proc.pid, signal.SIGTERM)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    heartbeat_file = Path(settings.heartbeat_file) if settings.heartbeat_file else None
    last_beat = 0.0
    escalated = 0
    try:
        while proc.poll() is None:
            since = stopping["since"]
            if since is None:
                try:
                    maint.tick()
                    now = time.monotonic()
                    if now - last_beat >= 5.0:
                        ledger.worker_heartbeat(worker.name, celery_pid=proc.pid)
                        last_beat = now
                        if heartbeat_file is not None:
                            heartbeat_file.touch()
                except redis.RedisError as exc:
                    log.warning("%s: Redis unavailable (%s); still trying", worker.name, exc)
            else:
                # The hand-back is bounded: a task stuck (say, on a Redis that is gone)
                # must not keep the worker from stopping. Cold shutdown, then SIGKILL.
                waited = time.monotonic() - since
                if escalated == 0 and waited > settings.shutdown_grace_s:
                    log.error("%s: still busy after %.0f s: cold shutdown", worker.name, waited)
                    _signal_tree(proc.pid, signal.SIGQUIT)
                    escalated = 1
                elif escalated == 1 and waited > settings.shutdown_grace_s + 15:
                    _signal_tree(proc.pid, signal.SIGKILL)
                    escalated = 2
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=1.0)
    finally:
        if proc.poll() is None:
            _signal_tree(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=settings.shutdown_grace_s)
            except subprocess.TimeoutExpired:
                _signal_tree(proc.pid, signal.SIGKILL)
                proc.wait()
        # One quick try: a worker whose Redis is gone should not wait to say goodbye.
        quick = Ledger(target.client(retry=Retry(NoBackoff(), 0), socket_timeout=5), settings)
        with contextlib.suppress(redis.RedisError):
            quick.unregister_worker(worker.name)
    return proc.returncode
