"""A ``farm run`` whose embedded Redis dies mid-run (SIGKILL, as the OOM killer would):
the run restarts it on its data and completes, and an operator command during the
outage says the run is live and restarting, instead of taking it for an ended run,
serving its data itself and deleting its ``redis.json``. A real ``farm run``, real
workers and Blender.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path

import pytest
from farm_testing import FARM, FAST, ROOT, wait_for

from farm.broker.embedded_redis import process_alive
from farm.sample import SampleInfo
from farm.storage.paths import redis_data_dir, redis_info_path

pytestmark = [pytest.mark.redis, pytest.mark.blender]


def test_a_local_run_survives_its_redis_dying(sample60: SampleInfo, tmp_path: Path) -> None:
    out = tmp_path / "out"
    cmd = [
        *FARM, "run", str(sample60.dataset_root), "--smpl", str(sample60.smpl_dir),
        "--out", str(out), "--run", "phoenix", "--profile", "fast", "--frames", "6",
        "--grid", "10", "--settle", "2", "--settle-max", "2", "--scale", "0.25",
        "--samples", "4", "--sequence", "outdoors_solo_00", "--sequence", "courtyard_pair_00",
    ]  # fmt: skip
    env = {**os.environ, **FAST.as_env(), "PYTHONUNBUFFERED": "1", "COLUMNS": "120"}
    log = tmp_path / "run.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=fh, stderr=subprocess.STDOUT)
    info_path = redis_info_path(out)
    try:
        wait_for(lambda: "running=1" in log.read_text() or "running=2" in log.read_text(),
                 300, f"a job to run ({log})")  # fmt: skip
        first = json.loads(info_path.read_text())
        os.kill(first["pid"], signal.SIGKILL)  # the run's Redis, alone
        wait_for(lambda: not process_alive(first["pid"]), 30, "the Redis to die")
        # An operator command during the outage: refused, and the run's record kept.
        status = subprocess.run([*FARM, "status", "--farm-out", str(out)], cwd=ROOT, env=env,
                                capture_output=True, text=True, timeout=120)  # fmt: skip
        during = json.loads(info_path.read_text()) if info_path.exists() else None
        rc = proc.wait(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = log.read_text()
    if status.returncode != 0:
        # The status ran while the Redis was down: refused, naming the live run.
        assert "is restarting it" in status.stderr + status.stdout, status.stderr
    # (Otherwise the run had restarted its Redis first, and the status read the live
    # run; the refusal itself is tested from a record below.)
    assert during is not None and during["owner_pid"] == proc.pid, during  # not deleted
    assert "held_by" not in during, during  # nobody else serves the live run's data
    assert rc == 0, text[-3000:]
    assert "restarting it on its data" in text and "the run goes on" in text, text[-3000:]
    assert "Traceback" not in text, text[-3000:]
    assert not info_path.exists()  # removed at the end, by its owner
    videos = [p for p in out.rglob("meta.json") if ".farm" not in p.parts]
    assert len(videos) >= 3, videos


def test_a_command_refuses_a_live_run_whose_redis_is_down(tmp_path: Path) -> None:
    """The refusal alone, from the record: a live owner (this test process) whose
    server pid has exited."""
    out = tmp_path / "out"
    info_path = redis_info_path(out)
    info_path.parent.mkdir(parents=True)
    dead = subprocess.Popen(["true"])
    dead.wait()
    info_path.write_text(json.dumps({"url": "unix:///nonexistent.sock", "pid": dead.pid,
                                     "owner_pid": os.getpid(), "run": "r"}))  # fmt: skip
    redis_data_dir(out).mkdir(parents=True, exist_ok=True)  # the run's data
    res = subprocess.run([*FARM, "status", "--farm-out", str(out)], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert res.returncode != 0
    assert "is live" in res.stderr and "is restarting it" in res.stderr, res.stderr
    assert json.loads(info_path.read_text())["owner_pid"] == os.getpid()
