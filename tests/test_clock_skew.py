"""Hosts whose clocks are minutes off: the worker registry, notes and every "since"
use Redis's clock (``TIME``), as leases do, so a worker 300 s behind is not silent and
one 300 s ahead does not expire every healthy worker.

Real ``farm worker`` processes run under libfaketime (``faketime`` from Debian,
installed by scripts/setup.sh), one 300 s behind and one 300 s ahead of the Redis
server; ``farm workers --json`` is read from a host 300 s ahead too.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path

import pytest
from farm_testing import FARM, FAST, start_redis, start_worker, stop_workers, wait_for

from farm.broker.connection import parse_redis_url
from farm.operator.views import worker_rows
from farm.scheduler.ledger import Ledger

pytestmark = [pytest.mark.redis]

LIBFAKETIME = Path("/usr/lib/x86_64-linux-gnu/faketime/libfaketime.so.1")
SKEW_S = 300


def _faked(offset_s: int) -> dict[str, str]:
    """The environment that runs a process (and its children) ``offset_s`` off."""
    assert LIBFAKETIME.exists(), "libfaketime is missing: run scripts/setup.sh"
    return {
        "LD_PRELOAD": str(LIBFAKETIME),
        # A constant offset: sleeps and timeouts keep the real pace. (The monotonic
        # clock is offset too: FAKETIME_DONT_FAKE_MONOTONIC breaks Python's sleep with
        # EINVAL in libfaketime 0.9.10.)
        "FAKETIME": f"{offset_s:+d}s",
        "FAKETIME_NO_CACHE": "1",
    }


def _start_skewed(url: str, name: str, offset_s: int, logs: Path):  # noqa: ANN202
    saved = dict(os.environ)
    os.environ.update(_faked(offset_s))
    try:
        return start_worker(url, name, FAST, logs)
    finally:
        os.environ.clear()
        os.environ.update(saved)


def test_the_faked_clock_is_really_off() -> None:
    """The premise: a process under the preload reads a clock 300 s ahead."""
    out = subprocess.run(
        ["python3", "-c", "import time; print(time.time())"],
        env={**os.environ, **_faked(SKEW_S)},
        capture_output=True,
        text=True,
        check=True,
    )
    assert abs(float(out.stdout) - time.time() - SKEW_S) < 5, out.stdout


def test_workers_with_skewed_clocks_are_all_alive(tmp_path: Path) -> None:
    srv = start_redis(tmp_path / "redis")
    behind = ahead = None
    try:
        led = Ledger(parse_redis_url(srv.url).client(), FAST)
        behind = _start_skewed(srv.url, "clock-behind", -SKEW_S, tmp_path / "logs")
        ahead = _start_skewed(srv.url, "clock-ahead", +SKEW_S, tmp_path / "logs")
        wait_for(
            lambda: {w.name for w in led.workers()} >= {"clock-behind", "clock-ahead"},
            120,
            f"both workers to register (logs {behind.log_path}, {ahead.log_path})",
        )
        # Several heartbeats and maintenance passes of both (1 s, 1-3 s in FAST): long
        # enough for the one ahead to have expired the other under the old code.
        time.sleep(max(8.0, 2 * FAST.lease_s))
        rows = {r.name: r for r in worker_rows(led)}
        server_now = led.server_time()
        fields = {n: led.worker_fields(n) for n in ("clock-behind", "clock-ahead")}
        cli = subprocess.run(
            [*FARM, "workers", "--json", "--redis", srv.url],
            env={**os.environ, **_faked(SKEW_S)},
            capture_output=True,
            text=True,
            timeout=120,
        )
        alive = behind.proc.poll() is None and ahead.proc.poll() is None
    finally:
        stop_workers(behind, ahead)
        srv.close()
    assert alive
    for name in ("clock-behind", "clock-ahead"):
        assert name in rows, (name, sorted(rows))
        row = rows[name]
        assert row.alive and row.state != "silent", row
        assert row.heartbeat_age_s <= FAST.lease_s, row
        f = fields[name]
        assert "expired_at" not in f, f
        # Stamped with the server's clock: within seconds of it, not 300 s off.
        for key in ("started_at", "heartbeat_at"):
            assert abs(int(f[key]) / 1000.0 - server_now) < 60, (name, key, f[key])
    assert cli.returncode == 0, cli.stderr
    shown = {w["name"]: w for w in json.loads(cli.stdout)["workers"]}
    for name in ("clock-behind", "clock-ahead"):
        assert shown[name]["alive"] is True, shown[name]
