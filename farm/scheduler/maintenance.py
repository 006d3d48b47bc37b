"""Keeping the ledger and the queue in step: expired leases, and lost messages.

:class:`Maintenance` (run by every ``farm worker`` and by ``farm run``; its operations
are atomic, so several at once are harmless) reaps the jobs of dead workers, publishes
jobs whose message was lost and retries whose back-off is over, and drops silent
workers from the registry (ARCHITECTURE.md, "Maintenance").
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable

import redis

from farm.scheduler.ledger import Ledger
from farm.settings import FarmSettings

log = logging.getLogger("farm.reaper")

Publish = Callable[[list[str]], None]

#: Every this many reconcile intervals, reconcile in full even if the counts agree
#: (duplicates in the broker can hide a missing message from the cheap check).
FULL_RECONCILE_EVERY = 10


class Maintenance:
    def __init__(
        self,
        ledger: Ledger,
        publish: Publish,
        settings: FarmSettings | None = None,
        *,
        broker: redis.Redis | None = None,
    ):
        self.ledger = ledger
        self.broker = broker or ledger.r
        self.publish = publish
        self.settings = settings or ledger.settings
        self._me = f"{socket.gethostname()}-{os.getpid()}"
        self._run_id: str | None = None
        self._last_reap = 0.0
        self._last_reconcile = 0.0
        self._reconciles = 0
        self._held_logged: float | None = None

    # -- the two repairs -----------------------------------------------------------

    def reap(self) -> list[str]:
        """Requeue and re-publish jobs whose lease expired; returns their ids."""
        requeued, failed = self.ledger.reap()
        held = self.ledger.reap_held_until
        if held is not None and held != self._held_logged:
            self._held_logged = held
            log.warning(
                "the ledger was unreachable for a while: no lease is reaped for %.0f s, so"
                " owners can renew theirs",
                held - self.ledger.server_time(),
            )
        if requeued:
            log.warning("lease expired, requeued: %s", ", ".join(requeued))
            self.publish(requeued)
        if failed:
            log.error("lost too often, failed: %s", ", ".join(failed))
        return requeued

    def reconcile(self, *, force: bool = False) -> list[str]:
        """Publish queued jobs that have no message in the broker; returns their ids."""
        from farm.broker.celery_app import broker_job_ids, broker_message_count

        lock = f"{self.ledger.p}:lock:reconcile"
        if not self.broker.set(lock, self._me, nx=True, ex=120):
            return []  # someone else is reconciling right now
        try:
            runs = self.ledger.runs()
            queued = sum(self.ledger.counts(run)["queued"] for run in runs)
            if queued == 0:
                return []
            if not force and queued <= broker_message_count(self.broker, self.settings.queue):
                return []
            present = broker_job_ids(self.broker, self.settings.queue)
            cutoff = self.ledger.server_time() - self.settings.reconcile_grace_s
            candidates = [
                job_id
                for run in runs
                if self.ledger.run_paused(run) is None  # resuming publishes those
                for job_id in self.ledger.queued_before(run, cutoff)
                if job_id not in present
            ]
            waiting = self.ledger.waiting_retries(candidates)  # published when due
            missing = [job_id for job_id in candidates if job_id not in waiting]
            if missing:
                log.warning("re-publishing %d queued jobs missing from the broker", len(missing))
                self.publish(missing)
            return missing
        finally:
            if self.broker.get(lock) == self._me:
                self.broker.delete(lock)

    # -- scheduling ----------------------------------------------------------------

    def _server_restarted(self) -> bool:
        run_id = self.broker.info("server").get("run_id")
        changed = self._run_id is not None and run_id != self._run_id
        self._run_id = run_id
        return changed

    def tick(self) -> None:
        """Do whatever is due now (call this often; it keeps its own intervals)."""
        now = time.monotonic()
        restarted = self._server_restarted()
        if restarted:
            log.warning("Redis restarted: reconciling the queue with the ledger")
        if now - self._last_reap >= self.settings.reaper_interval_s:
            self._last_reap = now
            self.reap()
            self.ledger.expire_workers(self.settings.worker_expire_s)
        self.publish_due_retries()
        if restarted or now - self._last_reconcile >= self.settings.reconcile_interval_s:
            self._last_reconcile = now
            self._reconciles += 1
            self.reconcile(force=restarted or self._reconciles % FULL_RECONCILE_EVERY == 0)

    def publish_due_retries(self) -> list[str]:
        """Publish the failed jobs whose back-off is over; returns their ids."""
        due = self.ledger.due_retries()
        if due:
            log.info("back-off over, publishing: %s", ", ".join(due))
            self.publish(due)
        return due

    def start(self) -> None:
        """The start-up pass: reap, then reconcile in full."""
        self._server_restarted()
        self._last_reap = self._last_reconcile = time.monotonic()
        self.reap()
        self.reconcile(force=True)

    def loop(self, stop: threading.Event, *, poll_s: float = 1.0) -> None:
        """Tick until ``stop`` is set, riding out Redis outages."""
        while not stop.wait(poll_s):
            try:
                self.tick()
            except redis.RedisError as exc:
                log.warning("maintenance: Redis unavailable (%s); retrying", exc)
