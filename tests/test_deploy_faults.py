"""The deployment faults of issue 21, each shown with the real parts it breaks.

Where test_deploy_files.py runs the entry point against a stand-in ``farm``, these run
the shipped scripts (docker/farm-entrypoint.sh, docker/farm-healthcheck.sh) with the real
``farm`` of this checkout, a real redis-server and real Blender jobs, so that what a
container would do is what the test sees: a CPU render worker that renders, a worker
whose health check stays green through a Redis outage, a dashboard whose output never
carries a token the operator gave it. The manifests' faults (an image kustomize cannot
rewrite, claims deleted with the namespace, ...) are checked on the files as
kustomize-built or as parsed.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from farm_testing import FAST, free_port, start_redis, stop_workers, tiny_run, wait_for

from farm.broker.embedded_redis import EmbeddedRedis
from farm.local.run import LocalWorker
from farm.scheduler.connection import LedgerConnection, connect
from farm.scheduler.ledger import JobState
from farm.scheduler.submit import submit_run
from farm.storage.layout import read_manifest, verify_checksums

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
K8S = ROOT / "deploy" / "k8s"
ENTRYPOINT = DOCKER / "farm-entrypoint.sh"
HEALTHCHECK = DOCKER / "farm-healthcheck.sh"

SOLO = "outdoors_solo_00"


def _job(run: str) -> str:
    return f"{run}/train/{SOLO}_s0_f00000"


def _video(out: Path) -> Path:
    return out / "train" / SOLO / f"{SOLO}_s0_f00000"


def _farm_env(**extra: str) -> dict[str, str]:
    """The environment a container gives the entry point: no FARM_* of the caller's,
    this checkout's ``farm`` and ``python3`` first on PATH, this checkout importable."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("FARM_", "AWS_"))}
    env.pop("CUDA_VISIBLE_DEVICES", None)
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "/usr/bin")])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


def start_entrypoint_worker(name: str, log_dir: Path, env: dict[str, str]) -> LocalWorker:
    """``farm-entrypoint.sh worker`` as a container's PID 1 would run it, in a session
    of its own (so that stop_workers ends its whole tree), logging to ``<name>.log``."""
    log_dir.mkdir(parents=True, exist_ok=True)
    log_path = log_dir / f"{name}.log"
    with log_path.open("ab") as log:
        proc = subprocess.Popen(
            [str(ENTRYPOINT), "worker"],
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
    return LocalWorker(name, proc, log_path)


def _log(w: LocalWorker) -> str:
    return w.log_path.read_text(errors="replace")[-6000:]


@pytest.fixture
def ledger(tmp_path: Path) -> Iterator[tuple[EmbeddedRedis, LedgerConnection]]:
    srv = start_redis(tmp_path / "redis")
    conn = connect(srv.url, settings=FAST)
    yield srv, conn
    conn.close()
    srv.close()


# --- 1. FARM_DEVICE=cpu: a CPU render worker ---------------------------------------------


@pytest.mark.redis
@pytest.mark.blender
def test_entrypoint_cpu_render_worker_renders_a_job(
    sample_root, ledger: tuple[EmbeddedRedis, LedgerConnection], tmp_path: Path
) -> None:
    """FARM_DEVICE=cpu (a box without GPUs, or settings.yaml's device set to cpu) used to
    start ``farm worker --device cpu --gpu 0``, which the device probe refuses (exit 2):
    no CPU render worker could start. Now it starts without --gpu and renders."""
    srv, conn = ledger
    out = tmp_path / "out"
    run = tiny_run("cpu", sample_root.dataset_root, sample_root.smpl_dir, out, sequences=(SOLO,))
    submit_run(conn.ledger, run, conn.publisher)
    env = _farm_env(
        **FAST.as_env(),
        FARM_REDIS_URL=srv.url,
        FARM_DEVICE="cpu",
        FARM_WORKER_STAGES="all",
        FARM_WORK_DIR=str(tmp_path / "work"),
        FARM_HEARTBEAT_FILE=str(tmp_path / "heartbeat"),
    )
    w = start_entrypoint_worker("cpu-render", tmp_path / "logs", env)
    try:
        wait_for(
            lambda: conn.ledger.state(_job("cpu")) is JobState.SUCCEEDED
            or w.proc.poll() is not None,
            300,
            f"the CPU render worker's job (log {w.log_path})",
            poll=0.5,
        )
        assert w.proc.poll() is None, f"the worker exited ({w.proc.returncode}):\n{_log(w)}"
    finally:
        stop_workers(w)
    log = _log(w)
    assert conn.ledger.state(_job("cpu")) is JobState.SUCCEEDED, log
    assert "--gpu" not in log and "on the CPU" in log, log
    video = _video(out)
    assert verify_checksums(video) == [] and len(read_manifest(video).frames) == 3
