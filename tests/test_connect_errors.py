"""Operator commands pointed at the wrong thing fail at once, in one line.

``--redis`` names a host and port; an operator who gets it wrong reaches a web server,
or a port that accepts and never answers (a firewall's tarpit, a stuck process). The
real ``farm`` command runs as a subprocess against real listeners on loopback: an HTTP
server from the standard library, one that answers every request with an HTTP error on
a kept-alive connection (a redis-py protocol error, which used to surface as a 280-line
traceback), and a socket that accepts and is silent (which used to hang for the
client's 30 s read timeout). Each must end in a few seconds with exit status 2 and one
line that names the URL, without its password, and says what was expected there.

``farm dashboard`` on a port that is already taken used to print the login link and
its token, then fail inside uvicorn; it must refuse first, in one line, and start
nothing (no Redis server on a stopped run's data).
"""

from __future__ import annotations

import contextlib
import http.server
import os
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from farm_testing import FARM, free_port, start_redis

pytestmark = pytest.mark.redis

PASSWORD = "s3cret-pw-" + "x" * 8
#: What a command may take, start-up included, against a listener that never answers
#: (the connect and read timeouts of an operator command are a few seconds).
TIME_BOUND_S = 15.0


def _env() -> dict[str, str]:
    # A wide console: rich would otherwise wrap a long line at 80 columns.
    env = {k: v for k, v in os.environ.items() if k != "FARM_REDIS_URL"}
    return {**env, "COLUMNS": "1000", "FARM_REDIS_URL": ""}


class _Listener:
    """A TCP listener on loopback, served by a thread, with one handler per connection."""

    def __init__(self, handle: object) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(16)
        self.port = self.sock.getsockname()[1]
        self.held: list[socket.socket] = []
        self._handle = handle
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.held.append(conn)
            threading.Thread(target=self._handle, args=(conn,), daemon=True).start()  # type: ignore[arg-type]

    def close(self) -> None:
        self.sock.close()
        for c in self.held:
            c.close()


def _http_keep_alive(conn: socket.socket) -> None:
    """Answers whatever arrives with an HTTP 400 and keeps the connection open."""
    try:
        while conn.recv(65536):
            conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")
    except OSError:
        pass


def _silent(conn: socket.socket) -> None:
    """Reads and never answers."""
    try:
        while conn.recv(65536):
            pass
    except OSError:
        pass


class _Quiet(http.server.BaseHTTPRequestHandler):
    def do_GET(self) -> None:  # noqa: N802 - the standard library's name
        self.send_response(200)
        self.end_headers()

    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture(scope="module")
def listeners() -> Iterator[dict[str, int]]:
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Quiet)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    keep = _Listener(_http_keep_alive)
    silent = _Listener(_silent)
    try:
        yield {"http": httpd.server_address[1], "http-keep-alive": keep.port, "silent": silent.port}
    finally:
        httpd.shutdown()
        httpd.server_close()
        keep.close()
        silent.close()


COMMANDS = {
    "status": ["status"],
    "requeue": ["requeue"],
    "logs": ["logs", "run/train/seqA_s0_f00000"],
    "exclude": ["exclude", "seqA_s0_f00000", "--reason", "other"],
    "dashboard": ["dashboard", "--port", "0"],
}
EXPECTED = {
    "http": "did not answer as a Redis server",
    "http-keep-alive": "did not answer as a Redis server",
    "silent": "did not answer within",
}


@pytest.mark.parametrize("kind", sorted(EXPECTED))
@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_redis_url_at_something_else_fails_in_one_line(
    listeners: dict[str, int], kind: str, command: str
) -> None:
    port = listeners[kind]
    args = COMMANDS[command]
    if command == "dashboard":
        args = ["dashboard", "--port", str(free_port())]
    url = f"redis://:{PASSWORD}@127.0.0.1:{port}/0"
    t0 = time.monotonic()
    res = subprocess.run(
        [*FARM, *args, "--redis", url], capture_output=True, text=True, timeout=120, env=_env()
    )
    took = time.monotonic() - t0
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2, res.stdout + res.stderr
    assert len(lines) == 1, res.stderr
    (line,) = lines
    assert line.startswith("error: ")
    assert f"redis://:***@127.0.0.1:{port}/0" in line
    assert EXPECTED[kind] in line and "expected a Redis server" in line, line
    assert PASSWORD not in res.stdout + res.stderr
    assert "login?token=" not in res.stdout + res.stderr  # the dashboard printed nothing
    assert took < TIME_BOUND_S, f"{command} against {kind} took {took:.1f} s"


def test_a_port_that_never_completes_the_connection_times_out_in_seconds() -> None:
    """A listener whose backlog is full drops new connections (as a firewall that drops
    packets does): the connect itself must give up after the operator timeout (it used
    to wait for redis-py's 10 s), and a port where nothing listens is refused at once."""
    full = socket.socket()
    full.bind(("127.0.0.1", 0))
    full.listen(0)
    port = full.getsockname()[1]
    fillers = []
    for _ in range(4):  # never accepted: they fill the backlog
        c = socket.socket()
        c.setblocking(False)
        with contextlib.suppress(BlockingIOError):
            c.connect(("127.0.0.1", port))
        fillers.append(c)
    free = free_port()
    try:
        t0 = time.monotonic()
        res = subprocess.run(
            [*FARM, "status", "--redis", f"redis://:{PASSWORD}@127.0.0.1:{port}/0"],
            capture_output=True, text=True, timeout=120, env=_env(),
        )  # fmt: skip
        took = time.monotonic() - t0
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert res.returncode == 2 and len(lines) == 1, res.stderr
        assert f"redis://:***@127.0.0.1:{port}/0" in lines[0]
        assert "no connection within 3 s" in lines[0] and "expected a Redis server" in lines[0]
        assert took < 9.0, f"the connect took {took:.1f} s"
        res = subprocess.run(
            [*FARM, "status", "--redis", f"redis://:{PASSWORD}@127.0.0.1:{free}/0"],
            capture_output=True, text=True, timeout=120, env=_env(),
        )  # fmt: skip
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert res.returncode == 2 and len(lines) == 1, res.stderr
        assert f"redis://:***@127.0.0.1:{free}/0" in lines[0] and "refused" in lines[0]
        assert PASSWORD not in res.stdout + res.stderr
    finally:
        for c in fillers:
            c.close()
        full.close()


# -- farm dashboard on a port in use ------------------------------------------------------


def test_dashboard_on_a_port_in_use_refuses_before_printing_a_token(tmp_path: Path) -> None:
    holder = socket.socket()
    holder.bind(("127.0.0.1", 0))
    holder.listen(1)
    port = holder.getsockname()[1]
    srv = start_redis(tmp_path / "redis")
    # A local run that has ended: its data, no live server.
    out = tmp_path / "out"
    ended = start_redis(out / ".farm" / "redis")
    ended.close()
    try:
        for where in (["--redis", srv.url], ["--farm-out", str(out)]):
            t0 = time.monotonic()
            res = subprocess.run(
                [*FARM, "dashboard", "--port", str(port), *where],
                capture_output=True, text=True, timeout=120, env=_env(),
            )  # fmt: skip
            text = res.stdout + res.stderr
            lines = [ln for ln in text.splitlines() if ln.strip()]
            assert res.returncode != 0, text
            assert len(lines) == 1, text
            assert f"127.0.0.1:{port}" in lines[0] and "in use" in lines[0], lines[0]
            assert "token" not in text.lower() and "ledger:" not in text
            assert time.monotonic() - t0 < TIME_BOUND_S
        # Nothing was started on the ended run's data, so nothing was recorded.
        assert not (out / ".farm" / "redis.json").exists()
        # The same port, once free, serves.
        holder.close()
        proc = subprocess.Popen(
            [*FARM, "dashboard", "--port", str(port), "--redis", srv.url],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=_env(), text=True,
        )  # fmt: skip
        try:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                try:
                    with socket.create_connection(("127.0.0.1", port), timeout=1):
                        break
                except OSError:
                    assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
                    time.sleep(0.2)
            else:
                raise AssertionError("the dashboard did not listen on the freed port")
        finally:
            proc.terminate()
            proc.wait(timeout=60)
    finally:
        holder.close()
        srv.close()
