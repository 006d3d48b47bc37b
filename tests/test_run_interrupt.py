"""Ctrl-C in `farm run`: said at once, the workers hand their jobs back, and the final
table is the ledger's after they did (a real run, real workers and Blender)."""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
from farm_testing import FARM, FAST, ROOT

from farm.broker.embedded_redis import EmbeddedRedis
from farm.sample import SampleInfo
from farm.scheduler.ledger import JobState, Ledger

pytestmark = [pytest.mark.redis, pytest.mark.blender, pytest.mark.slow]

STATES = [s.value for s in JobState]


def _lines(proc: subprocess.Popen[str]) -> queue.Queue[tuple[float, str | None]]:
    """The process's output lines as they come, each with when it came (None: the end)."""
    q: queue.Queue[tuple[float, str | None]] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            q.put((time.monotonic(), line.rstrip("\n")))
        q.put((time.monotonic(), None))

    threading.Thread(target=pump, daemon=True).start()
    return q


def _wait_line(q: queue.Queue[tuple[float, str | None]], pattern: str, timeout: float,
               seen: list[str]) -> float:  # fmt: skip
    """When the first line matching ``pattern`` came; fail after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        at, line = q.get(timeout=max(deadline - time.monotonic(), 0.01))
        if line is None:
            raise AssertionError(f"ended before {pattern!r}:\n" + "\n".join(seen))
        seen.append(line)
        if re.search(pattern, line):
            return at


def test_ctrl_c_says_so_at_once_and_the_final_table_is_the_ledgers(
    sample60: SampleInfo, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    cmd = [
        *FARM, "run", str(sample60.dataset_root), "--smpl", str(sample60.smpl_dir),
        "--out", str(out), "--run", "intr", "--profile", "fast", "--frames", "12",
        "--grid", "12", "--settle", "4", "--settle-max", "4", "--scale", "0.25",
        "--samples", "4",
    ]  # fmt: skip
    env = {**os.environ, **FAST.as_env(), "PYTHONUNBUFFERED": "1", "COLUMNS": "120"}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, text=True, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT)  # fmt: skip
    seen: list[str] = []
    try:
        q = _lines(proc)
        _wait_line(q, r"running=[1-9]", 240, seen)
        sent = time.monotonic()
        proc.send_signal(signal.SIGINT)
        said = _wait_line(q, r"stopping: the workers hand their running jobs back", 10, seen)
        assert said - sent < 3.0, f"said {said - sent:.1f} s after the Ctrl-C"
        assert proc.wait(timeout=120) != 0
        while (item := q.get(timeout=10))[1] is not None:
            seen.append(item[1])  # type: ignore[arg-type]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    total = next(line for line in seen if re.match(r"\W*total\b", line))
    printed = [int(n) for n in re.findall(r"\d+", total)]
    srv = EmbeddedRedis(out / ".farm" / "redis").start()
    try:
        by_state = Ledger(srv.client(), FAST).summary("intr").by_state
    finally:
        srv.close()
    assert by_state.get("running", 0) == 0, by_state  # every job was handed back
    assert printed == [by_state.get(s, 0) for s in STATES], (total, by_state)
