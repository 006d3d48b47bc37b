"""Child processes that do not outlive the process that started them.

A render farm leaves no orphans: a Blender process whose worker was SIGKILLed would go
on rendering (for hours, on a GPU) into a directory nobody will promote, and an
embedded Redis whose owner died would keep a socket that the next run trips over.
Linux's ``PR_SET_PDEATHSIG`` asks the kernel to signal the child when its parent dies,
which also covers the SIGKILL case that no signal handler can.

The kernel ties that signal to the *thread* that forked the child, not to the process:
a child started from a short-lived thread (a web server's worker pool retires idle
threads after seconds) is signalled when that thread exits, while its owner lives on.
:func:`popen_owned` starts children from one thread kept for the life of the process,
whichever thread asks, so their death signal means what it says: the process died.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import queue
import re
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from typing import Any, TypeVar

T = TypeVar("T")

_PR_SET_PDEATHSIG = 1


# Loaded once in the parent: the preexec function runs between fork and exec, where
# loading a library (the dynamic loader's locks) is best avoided.
_LIBC = (
    ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if sys.platform.startswith("linux")
    else None
)


def _prctl_pdeathsig(sig: int) -> None:
    if _LIBC is not None:
        _LIBC.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)


def child_preexec(
    *, new_session: bool = True, death_signal: int | None = signal.SIGKILL
) -> Callable[[], None]:
    """A ``preexec_fn`` for :class:`subprocess.Popen`: own process group and session
    (so a timeout can kill the whole tree with ``killpg``, and a terminal's Ctrl-C does
    not reach it), and a signal when the parent dies.

    The kernel sends the signal when the *thread* that started the child exits: start
    such children from a thread that lives as long as they should (the main thread),
    or with :func:`popen_owned` from any thread.
    """
    parent = os.getpid()

    def _preexec() -> None:
        if new_session:
            os.setsid()
        if death_signal is not None:
            _prctl_pdeathsig(death_signal)
            # The parent may have died between fork and prctl.
            if os.getppid() != parent:
                os.kill(os.getpid(), death_signal)

    return _preexec


def kill_group(pid: int, sig: int = signal.SIGKILL) -> bool:
    """Signal the process group led by ``pid``; False if it is already gone."""
    try:
        os.killpg(pid, sig)
        return True
    except ProcessLookupError:
        return False


#: Variables a Blender child never needs and must not see: the ledger's URL (its
#: password), the object store's keys, the dashboard's token. A scene script, an
#: add-on or a crash dump of the Blender process cannot leak what it was never given.
_SECRET_ENV = re.compile(
    r"^(FARM_REDIS_|FARM_S3_|FARM_DASHBOARD_TOKEN|AWS_|CELERY_BROKER|REDIS_PASSWORD)"
)


def secret_free_env() -> dict[str, str]:
    """This process's environment less the farm's secrets, unbuffered (for the
    Blender processes: a job, a device probe)."""
    env = {k: v for k, v in os.environ.items() if not _SECRET_ENV.match(k)}
    env["PYTHONUNBUFFERED"] = "1"
    return env


#: One line-buffered text pipe of a child's stdout and stderr together, in its order.
OUTPUT_PIPE: dict[str, Any] = {
    "stdout": subprocess.PIPE,
    "stderr": subprocess.STDOUT,
    "text": True,
    "errors": "replace",
    "bufsize": 1,
}


def popen_group(argv: Sequence[str]) -> subprocess.Popen[str]:
    """A child in its own session and process group (one ``killpg`` reaches all of
    it), killed if this process dies (a worker killed mid-job must not leave Blender
    rendering), its stdout and stderr one line-buffered text pipe, without the farm's
    secrets in its environment. The death signal is tied to the calling thread: call it
    from a thread that lives as long as the child should."""
    return subprocess.Popen(
        list(argv),
        stdin=subprocess.DEVNULL,
        preexec_fn=child_preexec(new_session=True, death_signal=signal.SIGKILL),
        env=secret_free_env(),
        **OUTPUT_PIPE,
    )


def end_process(proc: subprocess.Popen[Any], grace_s: float = 10.0) -> None:
    """SIGTERM, then SIGKILL if it is still there after ``grace_s``; reaped either way."""
    proc.terminate()
    try:
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def stop_group(proc: subprocess.Popen[Any], grace_s: float, wait_s: float | None = None) -> bool:
    """SIGTERM the child's process group, SIGKILL whatever is left after ``grace_s``,
    and reap it: within ``wait_s`` if given (False if the leader is still there then: a
    process stuck in a driver call dies only when the call returns), else however long
    it takes."""
    if kill_group(proc.pid, signal.SIGTERM):
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=grace_s)
    kill_group(proc.pid, signal.SIGKILL)  # children left in the group, or a stuck leader
    try:
        proc.wait(timeout=wait_s)
    except subprocess.TimeoutExpired:
        return False
    return True


class _Starter:
    """One daemon thread that runs the calls handed to it, for the life of the process.

    Daemon: it must never keep the interpreter alive, and it only ends when the whole
    process does (blocked on its queue, it never returns to Python during shutdown), so
    a death signal tied to it fires when the process dies and not before.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._calls: queue.SimpleQueue[tuple[Future[Any], Callable[[], Any]]] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None

    def call(self, fn: Callable[[], T]) -> T:
        """``fn()`` run on the starter thread; its result or its exception here."""
        with self._lock:
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(
                    target=self._loop, name="child-starter", daemon=True
                )
                self._thread.start()
        if threading.current_thread() is self._thread:
            return fn()  # a call from the starter itself would wait on itself
        future: Future[T] = Future()
        self._calls.put((future, fn))
        return future.result()

    def _loop(self) -> None:
        while True:
            future, fn = self._calls.get()
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(fn())
            except BaseException as exc:  # handed to the caller, who raises it
                future.set_exception(exc)


_STARTER = _Starter()


def _new_starter_after_fork() -> None:
    # The child of a fork has none of its parent's threads: it gets a starter of its own.
    global _STARTER
    _STARTER = _Starter()


os.register_at_fork(after_in_child=_new_starter_after_fork)


def popen_owned(
    args: Sequence[str],
    *,
    new_session: bool = True,
    death_signal: int = signal.SIGTERM,
    **popen_kwargs: Any,
) -> subprocess.Popen[bytes]:
    """:class:`subprocess.Popen` of a child that gets ``death_signal`` when this
    *process* dies, whichever thread calls (see the module docstring): the fork happens
    on the process's starter thread. ``popen_kwargs`` go to Popen (not ``preexec_fn``,
    which is :func:`child_preexec`'s)."""
    preexec = child_preexec(new_session=new_session, death_signal=death_signal)
    return _STARTER.call(lambda: subprocess.Popen(args, preexec_fn=preexec, **popen_kwargs))
