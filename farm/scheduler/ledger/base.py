"""The ledger's connection: client, settings, key names and the Lua scripts."""

from __future__ import annotations

import json
import uuid
from importlib import resources
from typing import Any

import redis

from farm.scheduler.ledger.records import Event
from farm.scheduler.priority import RunPriority
from farm.settings import FarmSettings


def lua_script(name: str) -> str:
    return resources.files("farm.scheduler").joinpath("lua", name).read_text()


def broker_priority_of(raw: str | None) -> int:
    """A ledger priority field's broker priority; a value this farm does not know (a
    newer farm's level) is normal rather than a failed publish."""
    try:
        return RunPriority.parse(raw).broker_priority
    except ValueError:
        return RunPriority.NORMAL.broker_priority


def event_from_fields(eid: str, f: dict[str, str]) -> Event:
    return Event(
        id=eid,
        job=f.get("job", ""),
        type=f.get("type", ""),
        ts=int(f.get("ts", 0)) / 1000.0,
        fields=f,
    )


def flat_fields(fields: dict[str, Any]) -> dict[str, str]:
    """Hash fields as strings; None drops the field, dicts and lists become JSON."""
    out: dict[str, str] = {}
    for k, v in fields.items():
        if v is None:
            continue
        if isinstance(v, dict | list | tuple):
            out[k] = json.dumps(v)
        elif isinstance(v, bool):
            out[k] = "1" if v else "0"
        else:
            out[k] = str(v)
    return out


class LedgerBase:
    """The client, the settings and the key names every part of the ledger shares, and
    its Lua scripts (one per state change, each atomic).

    A client must not cross a fork: build the ledger in the process that uses it.
    """

    def __init__(self, client: redis.Redis, settings: FarmSettings | None = None):
        self.r = client
        self.settings = settings or FarmSettings()
        self.p = self.settings.key_prefix
        self.reap_held_until: float | None = None
        common = lua_script("common.lua")
        self._scripts = {
            name: client.register_script(common + "\n" + lua_script(f"{name}.lua"))
            for name in (
                "add_jobs",
                "enqueue",
                "claim",
                "heartbeat",
                "complete",
                "fail",
                "release",
                "reap",
                "exclude",
                "include",
                "due_retries",
                "cancel",
                "run_stats",
                "changes",
                "fields",
                "members",
                "archive_run",
            )
        }

    def _call(self, name: str, *args: Any) -> Any:
        argv = [self.p, self.settings.event_stream_maxlen, *args]
        return self._scripts[name](keys=[], args=argv)

    def _lease_ms(self) -> int:
        return int(self.settings.lease_s * 1000)

    def _job_key(self, job_id: str) -> str:
        return f"{self.p}:job:{job_id}"

    def _run_key(self, run: str, suffix: str | None = None) -> str:
        return f"{self.p}:run:{run}" + (f":{suffix}" if suffix else "")

    def server_time(self) -> float:
        """Redis's clock (``TIME``), in seconds: the one clock every host of a farm
        shares. Leases, the worker registry, events and every "since" are stamped and
        judged with it, never with a host's own clock, which may be minutes off."""
        s, us = self.r.time()
        return s + us / 1e6

    def ledger_id(self) -> str:
        """This ledger's id, made on first use: what an output root is marked with
        (farm.storage.ledger_mark). A Redis restarted empty is another ledger."""
        key = f"{self.p}:ledger_id"
        self.r.set(key, uuid.uuid4().hex, nx=True)
        return str(self.r.get(key))

    def now_ms(self) -> int:
        """:meth:`server_time` in whole milliseconds, the unit the ledger stores."""
        s, us = self.r.time()
        return int(s) * 1000 + int(us) // 1000
