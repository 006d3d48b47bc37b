"""An attempt's hold on its job: the claimed job and its fencing token, the heartbeat
that renews the lease (and cancels the job when the lease is lost), SIGTERM while the
job runs, and the patience of the ledger writes that record finished work.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import FrameType
from typing import Any, TypeVar

import redis

from farm.contract import JobSpec
from farm.scheduler.ledger import JobRecord, Ledger
from farm.scheduler.plan import RunSettings
from farm.settings import FarmSettings
from farm.storage.layout import VideoKey
from farm.storage.roots import OutputRoot

log = logging.getLogger("farm.worker")

T = TypeVar("T")


@dataclass(frozen=True)
class OwnedJob:
    """A job this attempt has claimed and where its video goes: what every step after
    the claim needs, gathered once (the planned spec is parsed from the record once)."""

    rec: JobRecord
    token: str  # the attempt's fencing token: every ledger write after the claim names it
    attempt: int
    run: RunSettings
    root: OutputRoot
    key: VideoKey
    final: str  # the video's place in the output root, a path or a URL
    planned: JobSpec

    @property
    def job_id(self) -> str:
        return self.rec.id


class Shutdown:
    """SIGTERM while a job runs: remember it and cancel the job (Blender is killed)."""

    def __init__(self, cancel: threading.Event):
        self.cancel = cancel
        self.requested = False
        self._previous: Any = None

    def _handler(self, signum: int, frame: FrameType | None) -> None:
        self.requested = True
        self.cancel.set()

    def __enter__(self) -> Shutdown:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGTERM, self._handler)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)


class Heartbeat(threading.Thread):
    """Renews the lease every interval; on loss, sets ``lost`` and cancels the job."""

    def __init__(
        self, ledger: Ledger, job_id: str, token: str, interval_s: float, cancel: threading.Event
    ):
        super().__init__(name=f"heartbeat {job_id}", daemon=True)
        self.ledger, self.job_id, self.token = ledger, job_id, token
        self.interval_s = interval_s
        self.cancel = cancel
        self.lost = threading.Event()
        self.stopped = threading.Event()
        self.frames_done: int | None = None
        self.frames_expected: int | None = None
        self._lock = threading.Lock()

    def progress(self, done: int, total: int | None) -> None:
        """Report progress now (also renews the lease)."""
        with self._lock:
            self.frames_done, self.frames_expected = done, total
        self.beat()

    def beat(self) -> bool:
        try:
            ok = self.ledger.heartbeat(
                self.job_id,
                self.token,
                frames_done=self.frames_done,
                frames_expected=self.frames_expected,
            )
        except Exception as exc:  # Redis away: keep rendering, try again next beat
            log.warning("heartbeat of %s failed: %s", self.job_id, exc)
            return True
        if not ok and self.stopped.is_set():
            # A beat that was in flight when the attempt ended (one waiting out a Redis
            # outage outlives stop()'s join): the job completed or was handed back
            # meanwhile, so the refusal is no loss and cancels nothing.
            return False
        if not ok:
            log.warning("lease of %s lost: cancelling the job", self.job_id)
            self.lost.set()
            self.cancel.set()
        return ok

    def run(self) -> None:
        while not self.stopped.wait(self.interval_s):
            if not self.beat():
                return

    def stop(self) -> None:
        self.stopped.set()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout=10)


#: The ledger errors :func:`patient` waits out: the ledger cannot be reached, or it
#: refuses this worker's credentials (a password rotation under way). Any other Redis
#: error (an ACL denial, out of memory, a read-only replica) is no outage: it is the
#: worker's error, recorded as such at once.
LEDGER_UNREACHABLE = (redis.ConnectionError, redis.TimeoutError, redis.AuthenticationError)


def patient(settings: FarmSettings, call: Callable[[], T]) -> T:
    """A ledger write that records finished work (ownership before promotion, the
    completion, the failure), retried while the ledger is unreachable or refuses this
    worker's credentials, for up to ``record_patience_s`` (at least a lease): a render
    that finished during an outage is recorded when the ledger is back instead of
    thrown away. The ownership check after the outage decides: a lease the reaper held
    for its owner (reap.lua) is renewed, one taken over meanwhile is lost. Past the
    patience the error goes up, as an infrastructure fault (``procedure``): the lease
    expires and the job is rendered again, or completed from its manifest if it was
    promoted."""
    started = time.monotonic()
    deadline = started + max(settings.lease_s, settings.record_patience_s)
    delay, told = 0.5, 0.0
    while True:
        try:
            return call()
        except LEDGER_UNREACHABLE as exc:
            now = time.monotonic()
            if now + delay > deadline:
                raise
            if now - told >= 30.0 or told == 0.0:  # not a line per retry in a long outage
                log.warning(
                    "the ledger is unreachable (%s) for %.0f s; finished work waits for it"
                    " (up to %.0f s more)",
                    exc,
                    now - started,
                    deadline - now,
                )
                told = now
            time.sleep(delay)
            delay = min(delay * 2, 5.0)
