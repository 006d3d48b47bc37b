"""Reach the same ledger the workers use: a cluster's Redis URL or a local run's own.

``--redis URL`` names a cluster's ledger; ``--farm-out OUT`` a local run's, found
through ``OUT/.farm/redis.json`` (started on the run's data when no run is live, for
review after the run); otherwise ``FARM_REDIS_URL``. Operator commands fail fast and in
one line (:data:`OPERATOR_TIMEOUT_S`). Who owns a local run's server: ARCHITECTURE.md,
"A local run's ledger".
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import redis
from redis.backoff import ExponentialBackoff, NoBackoff
from redis.retry import Retry

from farm.broker.connection import RedisTarget, parse_redis_url
from farm.broker.embedded_redis import EmbeddedRedis, process_alive, read_info, read_live_info
from farm.errors import SettingsError
from farm.scheduler.ledger import Ledger
from farm.settings import FarmSettings
from farm.storage.paths import operator_lock_path, redis_data_dir, redis_info_path

if TYPE_CHECKING:
    from celery import Celery

    from farm.broker.celery_app import JobPublisher

#: An operator command's connect timeout, and the read timeout of its first PING: a
#: wrong address (a silent port, a firewall that drops packets) fails in seconds.
OPERATOR_TIMEOUT_S = 3.0
#: What a server should answer; said in every error about an address that is not one.
_EXPECTED = "expected a Redis server's reply to PING"


@dataclass
class LedgerConnection:
    """One operator's handle on the ledger (and, lazily, on the Celery broker).

    Close it when done: a server it started on a stopped local run's data is shut
    down cleanly (AOF and snapshot written) and its ``redis.json`` removed.
    """

    target: RedisTarget
    settings: FarmSettings
    source: str  # where the URL came from, for messages
    farm_out: Path | None = None
    server: EmbeddedRedis | None = field(default=None, repr=False)  # ours to stop
    holder: str = "operator command"
    #: A service (a worker, a local run) rides out a Redis restart with the client's
    #: own 30 s of retries; an operator command wants an answer and retries briefly.
    patient: bool = False
    _client: redis.Redis | None = field(default=None, repr=False)

    @classmethod
    def for_service(cls, url: str, settings: FarmSettings, source: str) -> LedgerConnection:
        """The connection of a long-running process (worker, local run, Celery task)."""
        return cls(target=parse_redis_url(url), settings=settings, source=source, patient=True)

    @property
    def client(self) -> redis.Redis:
        if self._client is None:
            self._client = (
                self.target.client()
                if self.patient
                else self.target.client(
                    retry=Retry(ExponentialBackoff(cap=0.5, base=0.05), retries=3),
                    socket_connect_timeout=OPERATOR_TIMEOUT_S,
                )
            )
        return self._client

    @cached_property
    def ledger(self) -> Ledger:
        return Ledger(self.client, self.settings)

    @cached_property
    def celery(self) -> Celery:
        from farm.broker.celery_app import make_celery

        return make_celery(self.target, self.settings)

    def publish(self, job_ids: list[str]) -> int:
        """Send "run job X" for each id (after the ledger moved them to ``queued``)."""
        if not job_ids:
            return 0
        return self.publisher(job_ids)

    @cached_property
    def publisher(self) -> JobPublisher:
        """The publish callable to hand to the planner and the maintenance loop."""
        from farm.broker.celery_app import JobPublisher

        return JobPublisher(
            self.celery,
            self.settings.queue,
            priorities=self.ledger.broker_priorities,
            routes=self.ledger.broker_routes,
        )

    def check(self) -> None:
        """Fail early, in one line, when the server does not answer as Redis does."""
        # A client without retries and with short timeouts: a dead socket should fail in
        # milliseconds and a silent port in seconds, not ride out a 30 s outage the way
        # a worker's client does.
        probe = self.target.client(
            retry=Retry(NoBackoff(), 0),
            retry_on_error=[],
            socket_connect_timeout=OPERATOR_TIMEOUT_S,
            socket_timeout=OPERATOR_TIMEOUT_S,
        )
        where = f"the ledger's Redis at {self.target.display} ({self.source})"
        try:
            probe.ping()
        except redis.AuthenticationError as exc:
            if not self.target.password:
                raise SettingsError(
                    f"{where} needs a password (redis://:PASSWORD@host...): {_line(exc)}"
                ) from None
            raise SettingsError(f"{where} refused the credentials: {_line(exc)}") from None
        except redis.ResponseError as exc:
            if "NOAUTH" in str(exc):
                raise SettingsError(
                    f"{where} needs a password (redis://:PASSWORD@host...)"
                ) from None
            raise SettingsError(
                f"{where} did not answer as a Redis server: {_line(exc)} ({_EXPECTED})"
            ) from None
        except redis.BusyLoadingError:
            raise SettingsError(
                f"{where} is loading its data into memory: try again in a moment"
            ) from None
        except redis.TimeoutError as exc:
            if "connect" in str(exc).lower():
                raise SettingsError(
                    f"cannot reach {where}: no connection within {OPERATOR_TIMEOUT_S:g} s"
                    " (expected a Redis server listening there)"
                ) from None
            raise SettingsError(
                f"{where} did not answer within {OPERATOR_TIMEOUT_S:g} s ({_EXPECTED};"
                " is it the Redis port?)"
            ) from None
        except (redis.ConnectionError, OSError) as exc:
            if "connecting to" in str(exc) or isinstance(exc, OSError):
                raise SettingsError(f"cannot reach {where}: {_line(exc)}") from None
            # Connected, then the peer closed or reset it: something that is not Redis.
            raise SettingsError(
                f"{where} did not answer as a Redis server: {_line(exc)} ({_EXPECTED})"
            ) from None
        except redis.RedisError as exc:  # a protocol error: it answered, but not in RESP
            raise SettingsError(
                f"{where} did not answer as a Redis server: {_line(exc)} ({_EXPECTED})"
            ) from None
        finally:
            probe.close()

    def reconnect(self) -> bool:
        """Find the ledger again after its server went away (a local run that ended:
        its server stops, and this process then serves the run's data itself).
        Returns False for a cluster URL, where the client's own retries apply."""
        if self.farm_out is None:
            return False
        if self.server is not None and self.server.running:
            return False  # our own server is up: nothing to find
        self.close()
        fresh = _local_run(self.farm_out, self.settings, self.holder)
        try:
            fresh.check()
        except SettingsError:
            fresh.close()
            raise
        self.target, self.source, self.server = fresh.target, fresh.source, fresh.server
        for name in ("ledger", "celery"):
            self.__dict__.pop(name, None)
        return True

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
        if "celery" in self.__dict__:
            with contextlib.suppress(Exception):
                self.celery.close()
        if self.server is not None:
            assert self.farm_out is not None
            with _farm_lock(self.farm_out):
                self.server.close()
                self.server = None
                # Not once a resumed `farm run` took the data over: then it is its.
                _unlink_if_owned(redis_info_path(self.farm_out))

    def __enter__(self) -> LedgerConnection:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _line(exc: BaseException, limit: int = 160) -> str:
    """An exception's message as one short line (a protocol error quotes raw bytes)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _unlink_if_owned(info_path: Path) -> None:
    """Remove ``redis.json`` if this process is the owner it names."""
    try:
        info = json.loads(info_path.read_text())
    except (OSError, ValueError):
        return
    if isinstance(info, dict) and info.get("owner_pid") == os.getpid():
        info_path.unlink(missing_ok=True)


@contextlib.contextmanager
def _farm_lock(farm_out: Path) -> Iterator[None]:
    """Serialise whatever may start, stop or record a server on a run's data."""
    lock = operator_lock_path(farm_out)
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _refuse_while_restarting(info_path: Path, farm_out: Path) -> None:
    """A ``farm run`` that is alive while its Redis is not is restarting it
    (:func:`restart_local_server`): the run is live, and its data is not to be served
    by anyone else (that server would take the live run for an ended one)."""
    info = read_info(info_path)
    if info is None or not process_alive(info.get("owner_pid")):
        return
    if info.get("held_by") is None and not process_alive(info.get("pid")):
        raise SettingsError(
            f"the local run {info.get('run')!r} under {farm_out} is live (farm run, pid"
            f" {info.get('owner_pid')}) but its Redis (pid {info.get('pid')}) is down: the run"
            " is restarting it; try again in a moment"
        )


def restart_local_server(farm_out: Path, server: EmbeddedRedis, run: str) -> None:
    """Start a ``farm run``'s embedded server again on its data after it died, on the
    same socket, and record it (its new pid) in ``redis.json``, under the output root's
    lock; its workers and open dashboards reconnect by themselves."""
    farm_out = Path(farm_out)
    with _farm_lock(farm_out):
        server.start()
        server.write_info(redis_info_path(farm_out), owner_pid=os.getpid(), run=run)


def _local_run(farm_out: Path, settings: FarmSettings, holder: str) -> LedgerConnection:
    """The ledger of the local run under ``farm_out``: its live server, or one we start
    on its data when the run has ended."""
    farm_out = Path(farm_out).resolve()
    info_path = redis_info_path(farm_out)
    data = redis_data_dir(farm_out)
    with _farm_lock(farm_out):
        _refuse_while_restarting(info_path, farm_out)
        info = read_live_info(info_path)  # None unless its owner process is alive
        if info is not None:
            url = info.get("url")
            if not isinstance(url, str) or not url:
                raise SettingsError(f"{info_path}, key 'url': expected the local run's Redis URL")
            return LedgerConnection(
                target=parse_redis_url(url), settings=settings, source=str(info_path),
                farm_out=farm_out, holder=holder,
            )  # fmt: skip
        if not data.is_dir():
            raise SettingsError(
                f"no local run under {farm_out}: {info_path} and {data} do not exist"
                " (give the --out folder of a `farm run`, or --redis URL for a cluster)"
            )
        server = EmbeddedRedis(data)
        server.start()
        server.write_info(info_path, owner_pid=os.getpid(), held_by=holder)
        return LedgerConnection(
            target=parse_redis_url(server.url),
            settings=settings,
            source=f"{data} (the run has ended; served by this {holder})",
            farm_out=farm_out,
            server=server,
            holder=holder,
        )


def _shut_down_operator_server(
    info: dict[str, object], holder: str, farm_out: Path, timeout_s: float
) -> None:
    """Stop the server an operator command started on a run's data (``SHUTDOWN SAVE``:
    everything it wrote is on disk) and wait until its process has exited."""
    url, pid = info.get("url"), info.get("pid")
    if not isinstance(url, str) or not isinstance(pid, int):
        raise SettingsError(
            f"{redis_info_path(farm_out)}: {holder} holds {farm_out} but its record names no"
            " server (keys 'url', 'pid'); stop it and run again"
        )
    client = parse_redis_url(url).client(
        retry=Retry(NoBackoff(), 0), retry_on_error=[], socket_timeout=timeout_s
    )
    try:
        client.execute_command("SHUTDOWN", "SAVE")
    except (redis.ConnectionError, redis.TimeoutError):
        pass  # the server closes the connection as it exits
    except redis.RedisError as exc:
        raise SettingsError(
            f"{holder} serves {farm_out}'s ledger and its Redis refused to shut down"
            f" ({_line(exc)}); stop it and run again"
        ) from None
    finally:
        client.close()
    deadline = time.monotonic() + timeout_s
    while process_alive(pid):
        if time.monotonic() > deadline:
            raise SettingsError(
                f"{holder} serves {farm_out}'s ledger and its Redis (pid {pid}) did not"
                f" stop within {timeout_s:g} s; stop it and run again"
            )
        time.sleep(0.05)


def serve_local_run(
    farm_out: Path, run: str, *, handover_timeout_s: float = 60.0
) -> tuple[EmbeddedRedis, str | None]:
    """The embedded server a ``farm run`` owns on its output root's data, started and
    recorded in ``redis.json``; and who served the data before it (``"farm dashboard
    (pid N)"``), if anyone did.

    An operator command that serves an ended run's data (the dashboard, left open for
    review) hands it over: its server is shut down cleanly and ours starts on the same
    files and the same socket, so its clients reconnect to the run's server without
    noticing. Another live run is never taken over: that is refused, naming it.
    """
    farm_out = Path(farm_out)
    info_path = redis_info_path(farm_out)
    with _farm_lock(farm_out):
        _refuse_while_restarting(info_path, farm_out)
        live = read_live_info(info_path)
        taken: str | None = None
        if live is not None:
            holder = live.get("held_by")
            if not isinstance(holder, str):
                raise SettingsError(
                    f"another local run is using {farm_out}: run {live.get('run')!r}"
                    f" (farm run, owner pid {live.get('owner_pid')}); wait for it or choose"
                    " another --out"
                )
            taken = f"{holder} (pid {live.get('owner_pid')})"
            _shut_down_operator_server(live, taken, farm_out, handover_timeout_s)
        server = EmbeddedRedis(redis_data_dir(farm_out))
        server.start()
        try:
            server.write_info(info_path, owner_pid=os.getpid(), run=run)
        except BaseException:
            server.close()
            raise
        return server, taken


def connect(
    redis_url: str | None = None,
    farm_out: Path | None = None,
    *,
    settings: FarmSettings | None = None,
    check: bool = True,
    holder: str = "operator command",
) -> LedgerConnection:
    """The ledger named by ``--redis``, else ``--farm-out``, else ``FARM_REDIS_URL``."""
    settings = settings or FarmSettings()
    if redis_url:
        conn = LedgerConnection(
            target=parse_redis_url(redis_url), settings=settings, source="--redis"
        )
    elif farm_out is not None:
        conn = _local_run(farm_out, settings, holder)
    elif settings.redis_url:
        conn = LedgerConnection(
            target=parse_redis_url(settings.redis_url), settings=settings, source="FARM_REDIS_URL"
        )
    else:
        raise SettingsError(
            "no ledger to read: give --redis URL (a cluster), --farm-out DIR (a local run's"
            " --out folder) or set FARM_REDIS_URL"
        )
    if check:
        try:
            conn.check()
        except SettingsError:
            conn.close()
            raise
    return conn
