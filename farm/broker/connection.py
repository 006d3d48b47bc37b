"""One Redis URL for the ledger (redis-py) and the Celery broker (kombu).

The two libraries spell the same server differently: redis-py wants ``unix://`` and
``ssl_*`` keyword arguments, kombu wants ``redis+socket://`` and a ``broker_use_ssl``
dict (given ``rediss://`` alone it silently falls back to not checking certificates).
An operator should give one URL and get the same server, the same password and the same
TLS checks on both paths, so the URL is parsed once here.

Accepted forms::

    redis://[user:password@]host[:port][/db]
    rediss://[user:password@]host[:port][/db]?ssl_cert_reqs=required&ssl_ca_certs=/ca.pem
             [&ssl_certfile=/client.pem&ssl_keyfile=/client.key&ssl_check_hostname=true]
    unix:///path/to/redis.sock[?db=N&password=...]
    redis+socket:///path/to/redis.sock[?virtual_host=N]

Passwords are never shown: :attr:`RedisTarget.display` masks them.
"""

from __future__ import annotations

import ssl
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import parse_qs, quote, unquote, urlsplit

import redis
from redis.backoff import ExponentialBackoff
from redis.retry import Retry

from farm.errors import SettingsError

_CERT_REQS = {
    "required": ssl.CERT_REQUIRED,
    "optional": ssl.CERT_OPTIONAL,
    "none": ssl.CERT_NONE,
}
_SSL_PATH_KEYS = ("ssl_ca_certs", "ssl_certfile", "ssl_keyfile")


@dataclass(frozen=True)
class RedisTarget:
    """A parsed Redis URL: how to reach the server with redis-py and with kombu."""

    scheme: str  # "redis" | "rediss" | "unix"
    host: str | None = None
    port: int = 6379
    path: str | None = None  # unix socket
    db: int = 0
    username: str | None = None
    password: str | None = None
    ssl_options: dict[str, Any] = field(default_factory=dict)

    @property
    def tls(self) -> bool:
        return self.scheme == "rediss"

    @property
    def display(self) -> str:
        """The URL with the password masked, for logs and status output."""
        auth = ""
        if self.username or self.password:
            auth = f"{self.username or ''}{':***' if self.password else ''}@"
        if self.scheme == "unix":
            return f"unix://{auth}{self.path}?db={self.db}"
        return f"{self.scheme}://{auth}{self.host}:{self.port}/{self.db}"

    def redis_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for :class:`redis.Redis`."""
        kw: dict[str, Any] = {
            "db": self.db,
            "username": self.username,
            "password": self.password,
            "decode_responses": True,
            "socket_timeout": 30.0,
            "health_check_interval": 15,
            # Short outages (a Redis restart with AOF) must not crash a worker in the
            # middle of a render: retry connection errors with back-off for ~30 s.
            "retry": Retry(
                ExponentialBackoff(cap=2.0, base=0.05), retries=20, is_retryable=_retryable
            ),
            "retry_on_error": [redis.ConnectionError, redis.TimeoutError],
        }
        if self.scheme == "unix":
            kw["unix_socket_path"] = self.path
        else:
            kw["host"] = self.host
            kw["port"] = self.port
            kw["socket_connect_timeout"] = 10.0
        if self.tls:
            kw["ssl"] = True
            kw.update(self.ssl_options)
        return kw

    def client(self, **overrides: Any) -> redis.Redis:
        kw = self.redis_kwargs()
        kw.update(overrides)
        return redis.Redis(**kw)

    @property
    def broker_url(self) -> str:
        """The URL for kombu's Redis transport (TLS options go in :attr:`broker_use_ssl`)."""
        auth = ""
        if self.username or self.password:
            auth = f"{quote(self.username or '', safe='')}"
            if self.password:
                auth += f":{quote(self.password, safe='')}"
            auth += "@"
        if self.scheme == "unix":
            return f"redis+socket://{auth}{self.path}?virtual_host={self.db}"
        return f"{self.scheme}://{auth}{self.host}:{self.port}/{self.db}"

    @property
    def broker_use_ssl(self) -> dict[str, Any] | None:
        """Celery's ``broker_use_ssl``: the same certificate checks as the ledger's."""
        if not self.tls:
            return None
        return {k: v for k, v in self.ssl_options.items() if k != "ssl_check_hostname"}


def _retryable(exc: Exception) -> bool:
    """Connection trouble is retried; a wrong password or certificate is not (it will
    not get better, and the operator should hear about it at once)."""
    if isinstance(exc, redis.AuthenticationError):
        return False
    text = str(exc)
    return not ("CERTIFICATE_VERIFY_FAILED" in text or "certificate verify failed" in text)


def parse_redis_url(url: str) -> RedisTarget:
    """Parse ``url`` into a :class:`RedisTarget`, or raise a :class:`SettingsError`."""
    try:
        parts = urlsplit(url)
    except ValueError as e:
        raise SettingsError(f"Redis URL {url!r} cannot be parsed: {e}") from None
    scheme = parts.scheme.lower()
    query = {k: v[-1] for k, v in parse_qs(parts.query, keep_blank_values=True).items()}
    username = unquote(parts.username) if parts.username else None
    password = unquote(parts.password) if parts.password else None
    if "password" in query:
        password = query.pop("password")

    def _db(text: str | None, what: str) -> int:
        if text in (None, ""):
            return 0
        try:
            db = int(text)
        except ValueError:
            raise SettingsError(
                f"Redis URL {_mask(url)}: {what} must be a number, got {text!r}"
            ) from None
        if db < 0:
            raise SettingsError(f"Redis URL {_mask(url)}: {what} must be >= 0, got {db}")
        return db

    if scheme in ("unix", "redis+socket", "socket"):
        path = unquote(parts.path)
        if not path.startswith("/"):
            raise SettingsError(f"Redis URL {_mask(url)}: expected an absolute socket path")
        db = _db(query.pop("db", None) or query.pop("virtual_host", None), "db")
        return RedisTarget(scheme="unix", path=path, db=db, username=username, password=password)

    if scheme not in ("redis", "rediss"):
        raise SettingsError(
            f"Redis URL {_mask(url)}: expected scheme redis://, rediss://, unix:// or"
            f" redis+socket://, got {parts.scheme!r}"
        )
    if not parts.hostname:
        raise SettingsError(f"Redis URL {_mask(url)}: expected a host name")
    try:
        port = parts.port or 6379
    except ValueError:
        raise SettingsError(f"Redis URL {_mask(url)}: the port is not a number") from None
    db = _db(parts.path.lstrip("/") or query.pop("db", None), "database number")

    ssl_options: dict[str, Any] = {}
    if scheme == "rediss":
        reqs = query.pop("ssl_cert_reqs", "required").lower()
        reqs = {"cert_required": "required", "cert_optional": "optional", "cert_none": "none"}.get(
            reqs, reqs
        )
        if reqs not in _CERT_REQS:
            raise SettingsError(
                f"Redis URL {_mask(url)}: ssl_cert_reqs must be one of {list(_CERT_REQS)},"
                f" got {reqs!r}"
            )
        ssl_options["ssl_cert_reqs"] = _CERT_REQS[reqs]
        for key in _SSL_PATH_KEYS:
            if query.get(key):
                ssl_options[key] = query.pop(key)
        check = query.pop("ssl_check_hostname", "")
        if check:
            ssl_options["ssl_check_hostname"] = check.lower() in ("1", "true", "yes")
    else:
        for key in (*_SSL_PATH_KEYS, "ssl_cert_reqs", "ssl_check_hostname"):
            if key in query:
                raise SettingsError(f"Redis URL {_mask(url)}: {key} needs the rediss:// scheme")
    if query:
        raise SettingsError(f"Redis URL {_mask(url)}: unknown parameters {sorted(query)}")
    return RedisTarget(
        scheme=scheme,
        host=parts.hostname,
        port=port,
        db=db,
        username=username,
        password=password,
        ssl_options=ssl_options,
    )


def _mask(url: str) -> str:
    parts = urlsplit(url)
    if parts.password:
        netloc = parts.netloc.replace(f":{parts.password}@", ":***@")
        return parts._replace(netloc=netloc).geturl()
    return url
