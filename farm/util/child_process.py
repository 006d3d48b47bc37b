"""Child processes that do not outlive the process that started them.

A render farm leaves no orphans: a Blender process whose worker was SIGKILLed would go
on rendering (for hours, on a GPU) into a directory nobody will promote, and an
embedded Redis whose owner died would keep a socket that the next run trips over.
Linux's ``PR_SET_PDEATHSIG`` asks the kernel to signal the child when its parent dies,
which also covers the SIGKILL case that no signal handler can.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys
from collections.abc import Callable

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
    such children from a thread that lives as long as they should (the main thread).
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
