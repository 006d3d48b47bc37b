"""``farm dashboard``: the web dashboard on a local port (uvicorn).

It binds to 127.0.0.1 by default: on a cluster, reach it through an SSH tunnel or a
``kubectl port-forward``, or bind it elsewhere with ``--host`` knowing that anyone who
can reach the port can read the run (changing it still needs the token).

The port is bound before anything else happens, and uvicorn serves that very socket:
a port in use is one line and exit status 2, before a login link (and its token) is
printed or a Redis server is started on a stopped run's data.
"""

from __future__ import annotations

import errno
import ipaddress
import os
import signal
import socket
import threading
from pathlib import Path
from types import FrameType
from typing import Annotated, NoReturn

import typer
from rich.markup import escape

from farm.cli.app import app
from farm.cli.console import stderr_console
from farm.cli.exit_codes import ExitCode, exit_code_for
from farm.cli.options import FarmOutOpt, RedisOpt
from farm.errors import FarmError

console = stderr_console()


def _exit_on_sigterm(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(ExitCode.OK)


def _fail(exc: Exception) -> NoReturn:
    """One line on stderr (never wrapped, nothing read as markup) and exit status 2
    (:func:`~farm.cli.exit_codes.exit_code_for`: every error here is of the input)."""
    console.print(f"[red]error:[/red] {escape(str(exc))}", highlight=False, soft_wrap=True)
    raise typer.Exit(exit_code_for(exc)) from None


def _bind(host: str, port: int) -> socket.socket:
    """A socket bound to ``host:port`` (as uvicorn binds one), or a one-line FarmError."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    shown = f"[{host}]" if ":" in host else host
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise FarmError(
                f"cannot listen on {shown}:{port}: the port is in use (another farm"
                " dashboard?); choose another with --port"
            ) from None
        raise FarmError(f"cannot listen on {shown}:{port}: {exc.strerror or exc}") from None
    return sock


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@app.command("dashboard")
def dashboard_command(
    redis_url: RedisOpt = None,
    farm_out: FarmOutOpt = None,
    host: Annotated[str, typer.Option("--host", help="Address to bind.")] = "127.0.0.1",
    port: Annotated[
        int, typer.Option("--port", min=1, max=65535, help="Port to listen on.")
    ] = 8321,
    token: Annotated[
        str | None,
        typer.Option(
            "--token",
            help="Token for actions (default: FARM_DASHBOARD_TOKEN, else a new one is printed).",
        ),
    ] = None,
    run: Annotated[
        str | None,
        typer.Option(
            "--run", help="Run name: the run to open first (default: the only run, else the list)."
        ),
    ] = None,
    output_root: Annotated[
        Path | None,
        typer.Option(
            "--output-root",
            help="Where the run's videos are, if not where the ledger says: a path here"
            " (where the output root is mounted on this machine).",
        ),
    ] = None,  # fmt: skip
    poll: Annotated[
        float, typer.Option("--poll", min=0.5, help="Seconds between live updates.")
    ] = 3.0,
    allowed_host: Annotated[
        list[str] | None,
        typer.Option(
            "--allowed-host",
            envvar="FARM_DASHBOARD_ALLOWED_HOSTS",
            help="A host name browsers reach the dashboard by (repeatable; '*.example.org'"
            " for a domain); localhost, IP addresses and, on 0.0.0.0, this machine's name"
            " are always served, any other Host header is refused (DNS rebinding).",
        ),
    ] = None,
) -> None:
    """Web dashboard: progress, jobs, workers, and review with exclude/include/re-queue."""
    import uvicorn

    from farm.dashboard import auth
    from farm.dashboard.app import Dashboard, create_app
    from farm.dashboard.hosts import allowed_hosts
    from farm.scheduler.connection import connect

    token = token or os.environ.get(auth.TOKEN_ENV) or None
    # Only a token made here is printed. One the operator gave (--token, the variable,
    # or a file the image's entry point read into it) is already theirs, and printing
    # it would copy a secret into `docker logs`, `kubectl logs` and log shippers.
    generated = token is None
    token = token or auth.new_token()
    try:
        auth.check_token_strength(token)
        if output_root is not None and not output_root.is_dir():
            raise FarmError(f"--output-root {output_root} is not a directory")
        sock = _bind(host, port)  # before a token is printed or a server started
    except (FarmError, ValueError) as exc:
        _fail(exc)
    try:
        conn = connect(redis_url, farm_out, holder="farm dashboard")
    except (FarmError, ValueError) as exc:
        sock.close()
        _fail(exc)
    try:
        dash = Dashboard(
            conn=conn,
            token=token,
            output_root=output_root.resolve() if output_root else None,
            default_run=run,
            poll_s=poll,
            hosts=allowed_hosts(host, allowed_host or ()),
        )
        web = create_app(dash)
        shown = f"[{host}]" if ":" in host else host
        console.print(f"ledger: {conn.target.display} ({conn.source})", highlight=False)
        if not _is_loopback(host):
            console.print(
                f"[yellow]warning:[/yellow] listening on {host}: anyone who reaches this port"
                " can read the run (actions still need the token)"
            )
        if generated:
            login = f"http://{shown}:{port}/login?token={token}"
            how = f"open this link once to enable actions: {login}"
        else:
            how = (
                f"to enable actions, open http://{shown}:{port}/login?token=<your token>"
                " once, with the token you set"
            )
        console.print(f"dashboard: http://{shown}:{port}/\n{how}", highlight=False, soft_wrap=True)
        # uvicorn re-raises SIGTERM once it has shut down; turn that into an exit that
        # runs the clean-up below (stop a Redis we started, remove its redis.json).
        signal.signal(signal.SIGTERM, _exit_on_sigterm)
        threading.Thread(target=dash.warm, name="warm-up", daemon=True).start()
        config = uvicorn.Config(web, host=host, port=port, log_level="warning", access_log=False)
        uvicorn.Server(config).run(sockets=[sock])  # the socket bound above
    finally:
        sock.close()
        conn.close()
