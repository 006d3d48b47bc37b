"""An operator's commands to one worker: drain, resume, stop.

Each worker has a control hash under the operator-only prefix
(``<prefix>:ctl:worker:<name>``: command, by, at) that its Redis user may read but not
write (docker/redis-acl.sh), and every command also goes to one history stream of all
workers (``<prefix>:ctl:worker_history``), kept apart from any run because a worker
serves every run. The worker reads its hash at each registry heartbeat and before each
claim; what it did about it goes into its own registry entry, never into the control key.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from farm.scheduler.ledger.base import LedgerBase

#: How many commands the history stream keeps (roughly: trimmed with ``~``).
HISTORY_MAXLEN = 1000


class WorkerCommand(StrEnum):
    """What an operator may ask of a worker."""

    DRAIN = "drain"  # finish the current job, claim no more
    RESUME = "resume"  # claim again (a quarantined worker after its probe passes again)
    STOP = "stop"  # hand the current job back, as SIGTERM does, and exit


@dataclass(frozen=True)
class WorkerControl:
    """One command to a worker: what, who asked, when (epoch seconds)."""

    worker: str
    command: WorkerCommand
    by: str
    at: float

    @property
    def at_ms(self) -> int:
        return int(round(self.at * 1000))


class WorkerControlMixin(LedgerBase):
    """An operator's commands to one worker, and their history."""

    def _worker_ctl_key(self, name: str) -> str:
        return f"{self.p}:ctl:worker:{name}"

    def _worker_history_key(self) -> str:
        return f"{self.p}:ctl:worker_history"

    def set_worker_control(
        self, name: str, command: WorkerCommand | str, *, who: str
    ) -> WorkerControl:
        """Record ``command`` for worker ``name`` (replacing the one before) and in the
        history; the worker acts on it at its next heartbeat."""
        cmd = WorkerCommand(command)
        now_ms = self.now_ms()
        pipe = self.r.pipeline()
        pipe.hset(
            self._worker_ctl_key(name), mapping={"command": cmd.value, "by": who, "at": now_ms}
        )
        pipe.xadd(
            self._worker_history_key(),
            {"worker": name, "command": cmd.value, "by": who, "at": now_ms},
            maxlen=HISTORY_MAXLEN,
            approximate=True,
        )
        pipe.execute()
        return WorkerControl(name, cmd, who, now_ms / 1000.0)

    def worker_control(self, name: str) -> WorkerControl | None:
        """The last command given to worker ``name``; None if it never had one."""
        cmd, by, at = self.r.hmget(self._worker_ctl_key(name), "command", "by", "at")
        return _control(name, cmd, by, at)

    def worker_controls(self, names: list[str]) -> list[WorkerControl | None]:
        """:meth:`worker_control` of each name, in one round trip."""
        pipe = self.r.pipeline(transaction=False)
        for name in names:
            pipe.hmget(self._worker_ctl_key(name), "command", "by", "at")
        return [_control(name, *fields) for name, fields in zip(names, pipe.execute(), strict=True)]

    def worker_control_history(
        self, count: int = 50, *, worker: str | None = None
    ) -> list[WorkerControl]:
        """The newest commands to workers first (of one worker if ``worker``)."""
        out: list[WorkerControl] = []
        raw = self.r.xrevrange(self._worker_history_key(), count=None if worker else count)
        for _, f in raw:
            if worker and f.get("worker") != worker:
                continue
            c = _control(f.get("worker", ""), f.get("command"), f.get("by"), f.get("at"))
            if c is not None:
                out.append(c)
            if len(out) >= count:
                break
        return out


def _control(name: str, cmd: str | None, by: str | None, at: str | None) -> WorkerControl | None:
    if not cmd or cmd not in WorkerCommand._value2member_map_:
        return None
    return WorkerControl(name, WorkerCommand(cmd), by or "", int(at or 0) / 1000.0)
