"""Which ``Host`` headers the dashboard answers: a defence against DNS rebinding.

A web page the operator opens elsewhere can point a name of its own (``evil.example``)
at 127.0.0.1 once the page has loaded; the browser then takes the dashboard for part of
that site and lets the page read job lists, logs, ``/metrics`` and the dataset's frames.
Such a request still names the attacker's host in its ``Host`` header, so the dashboard
serves only the names it was started for (:func:`allowed_hosts`) and refuses the rest
with 421 Misdirected Request before any route runs.

An IP literal is always allowed: a page's origin is then that very address, not
another site's, so the browser's same-origin rule already keeps other pages out.
"""

from __future__ import annotations

import ipaddress
import socket
from collections.abc import Iterable

from starlette.responses import PlainTextResponse
from starlette.types import ASGIApp, Receive, Scope, Send

_LOOPBACK_NAMES = ("localhost",)
_WILDCARDS = ("0.0.0.0", "::", "")


def allowed_hosts(bind: str, extra: Iterable[str] = ()) -> frozenset[str]:
    """The host names served when bound to ``bind``, lower case, without ports.

    ``localhost`` and the names given (``--allowed-host``); for a wildcard bind
    (``0.0.0.0``, ``::``) also this machine's host name and fully qualified name, which
    is what a colleague types. ``*.example.org`` allows every name under it."""
    names = {*_LOOPBACK_NAMES, *(n.strip().lower().rstrip(".") for n in extra if n.strip())}
    if bind in _WILDCARDS:
        names.update(n.lower() for n in (socket.gethostname(), socket.getfqdn()) if n)
    elif not _is_ip(bind):
        names.add(bind.lower().rstrip("."))
    return frozenset(names)


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        return False
    return True


def host_name(header: str) -> str:
    """The name part of a ``Host`` header: ``[::1]:8321`` -> ``::1``, ``A.b:80`` -> ``a.b``."""
    header = header.strip().lower()
    if header.startswith("["):
        return header[1 : header.find("]")] if "]" in header else header
    name, _, port = header.rpartition(":")
    if name and port.isdigit():
        header = name
    return header.rstrip(".")


def host_allowed(header: str | None, allowed: frozenset[str]) -> bool:
    if not header:
        return False
    name = host_name(header)
    if _is_ip(name) or name in allowed:
        return True
    return any(a.startswith("*.") and name.endswith(a[1:]) for a in allowed)


class HostGuard:
    """ASGI middleware: 421 for an HTTP request whose ``Host`` is not served (a
    WebSocket is closed with 1008, policy violation, before it is accepted)."""

    def __init__(self, app: ASGIApp, allowed: frozenset[str]) -> None:
        self.app = app
        self.allowed = allowed

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] in ("http", "websocket"):
            headers = dict(scope.get("headers") or [])
            host = headers.get(b"host", b"").decode("latin-1")
            if not host_allowed(host, self.allowed):
                if scope["type"] == "websocket":  # refused before it is accepted
                    await send({"type": "websocket.close", "code": 1008})
                    return
                response = PlainTextResponse(
                    f"this dashboard does not serve the host {host_name(host)!r}"
                    f" (start it with --allowed-host {host_name(host) or 'NAME'} to serve it)",
                    status_code=421,
                )
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)
