"""The registry of live workers: their heartbeats, current jobs and counts."""

from __future__ import annotations

from typing import Any

from farm.broker.queues import dropped_key
from farm.scheduler.ledger.base import LedgerBase
from farm.scheduler.ledger.records import WorkerInfo


class WorkerRegistryMixin(LedgerBase):
    """The registry of live workers: their heartbeats, current jobs and counts."""

    def register_worker(self, name: str, info: dict[str, Any]) -> None:
        now_ms = self.now_ms()
        key = f"{self.p}:worker:{name}"
        pipe = self.r.pipeline()
        pipe.delete(key)
        pipe.hset(
            key,
            mapping={
                **{k: str(v) for k, v in info.items()},
                "started_at": now_ms,
                "heartbeat_at": now_ms,
            },
        )
        pipe.zadd(f"{self.p}:workers", {name: now_ms})
        pipe.execute()

    def worker_heartbeat(self, name: str, **fields: Any) -> None:
        now_ms = self.now_ms()
        pipe = self.r.pipeline()
        pipe.hset(
            f"{self.p}:worker:{name}",
            mapping={"heartbeat_at": now_ms, **{k: str(v) for k, v in fields.items()}},
        )
        pipe.zadd(f"{self.p}:workers", {name: now_ms})
        pipe.execute()

    def set_worker_job(self, name: str, job_id: str | None) -> None:
        self.r.hset(f"{self.p}:worker:{name}", "current_job", job_id or "")

    def expire_workers(self, older_than_s: float) -> list[str]:
        """Take workers not seen for ``older_than_s`` off the registry (a SIGKILLed or
        lost machine never unregisters); their entries are kept an hour for operators
        who look for them, marked expired. Returns their names."""
        cutoff = self.now_ms() - int(older_than_s * 1000)
        names = self.r.zrangebyscore(f"{self.p}:workers", "-inf", cutoff)
        if names:
            now_ms = self.now_ms()
            pipe = self.r.pipeline()
            for name in names:
                pipe.zrem(f"{self.p}:workers", name)
                pipe.hset(
                    f"{self.p}:worker:{name}",
                    mapping={"expired_at": now_ms, "current_job": ""},
                )
                pipe.expire(f"{self.p}:worker:{name}", 3600)
            pipe.execute()
        return list(names)

    def worker_fields(self, name: str) -> dict[str, str]:
        return self.r.hgetall(f"{self.p}:worker:{name}")

    def count_worker_job(self, name: str, *, succeeded: bool, frames: int = 0) -> None:
        """A job this worker finished: counted in its registry entry (worker health)."""
        pipe = self.r.pipeline(transaction=False)
        pipe.hincrby(f"{self.p}:worker:{name}", "jobs_done" if succeeded else "jobs_failed", 1)
        if frames:
            pipe.hincrby(f"{self.p}:worker:{name}", "frames_written", int(frames))
        pipe.execute()

    def worker_took_task(self, name: str) -> None:
        """Count a message this worker's pool took (the consumer watch reads it)."""
        self.r.hincrby(f"{self.p}:worker:{name}", "tasks_seen", 1)

    def broker_dropped(self) -> dict[str, int]:
        """The broker entries the workers dropped as corrupt, by reason (counted by
        their transport, :mod:`farm.broker.transport`)."""
        raw = self.r.hgetall(dropped_key(self.p))
        return {str(k): int(v) for k, v in raw.items()}

    def set_worker_fields(self, name: str, **fields: Any) -> None:
        """Fields of a worker's registry entry (its state: paused, quarantined, ...)."""
        self.r.hset(f"{self.p}:worker:{name}", mapping={k: str(v) for k, v in fields.items()})

    def unregister_worker(self, name: str) -> None:
        pipe = self.r.pipeline()
        pipe.zrem(f"{self.p}:workers", name)
        pipe.hset(
            f"{self.p}:worker:{name}",
            mapping={"stopped_at": self.now_ms(), "current_job": ""},
        )
        pipe.execute()

    def workers(self, *, alive_within_s: float | None = None) -> list[WorkerInfo]:
        """Registered workers, most recently seen first."""
        lo = "-inf" if alive_within_s is None else self.now_ms() - int(alive_within_s * 1000)
        names = self.r.zrevrangebyscore(f"{self.p}:workers", "+inf", lo, withscores=True)
        pipe = self.r.pipeline(transaction=False)
        for name, _ in names:
            pipe.hgetall(f"{self.p}:worker:{name}")
        return [
            WorkerInfo(name=n, heartbeat_at=s / 1000.0, fields=h)
            for (n, s), h in zip(names, pipe.execute(), strict=True)
        ]
