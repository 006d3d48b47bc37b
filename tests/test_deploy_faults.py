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
            lambda: (
                conn.ledger.state(_job("cpu")) is JobState.SUCCEEDED or w.proc.poll() is not None
            ),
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


# --- 4. the dashboard prints only a token it made itself -----------------------------------

#: Distinctive, so that a leak anywhere in the output is found by a substring search.
OPERATOR_TOKEN = "Operator-Token-9fQ2xL7mZp4Kw8"


def _serve_dashboard(cmd: list[str], env: dict[str, str], port: int, log: Path) -> str:
    """Run a dashboard until it answers, check that the operator's token (and no other)
    is the one in force, stop it with SIGTERM as Docker would; return all it wrote."""
    import httpx

    with log.open("wb") as fh:
        proc = subprocess.Popen(
            cmd, stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT, env=env
        )
    try:

        def answers() -> bool:
            if proc.poll() is not None:
                raise AssertionError(f"the dashboard exited:\n{log.read_text(errors='replace')}")
            return _answers(port)

        wait_for(answers, 60, "the dashboard to answer", poll=0.2)
        base = f"http://127.0.0.1:{port}"
        ok = httpx.get(f"{base}/login", params={"token": OPERATOR_TOKEN}, timeout=5)
        wrong = httpx.get(f"{base}/login", params={"token": "x" * 24}, timeout=5)
        assert ok.status_code == 303 and wrong.status_code == 403, (ok, wrong)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
    return log.read_text(errors="replace")


@pytest.mark.redis
@pytest.mark.parametrize("given", ["variable", "file"])
def test_dashboard_never_prints_a_token_it_was_given(
    given: str, ledger: tuple[EmbeddedRedis, LedgerConnection], tmp_path: Path
) -> None:
    """A token given by FARM_DASHBOARD_TOKEN (`farm dashboard` itself) or by
    FARM_DASHBOARD_TOKEN_FILE (the image's entry point, as compose and the Kubernetes
    Deployment give it) is in force but never in the output, which lands in `docker
    logs` / `kubectl logs`; the output still says how to log in."""
    srv, _ = ledger
    port = free_port()
    if given == "variable":
        env = _farm_env(FARM_REDIS_URL=srv.url, FARM_DASHBOARD_TOKEN=OPERATOR_TOKEN)
        cmd = ["farm", "dashboard", "--port", str(port)]
    else:
        secret = tmp_path / "dashboard_token"
        secret.write_text(OPERATOR_TOKEN + "\n")
        secret.chmod(0o600)
        env = _farm_env(
            FARM_REDIS_URL=srv.url,
            FARM_DASHBOARD_TOKEN_FILE=str(secret),
            FARM_DASHBOARD_HOST="127.0.0.1",
            FARM_DASHBOARD_PORT=str(port),
        )
        cmd = [str(ENTRYPOINT), "dashboard"]
    out = _serve_dashboard(cmd, env, port, tmp_path / "dashboard.log")
    assert f"http://127.0.0.1:{port}/" in out, out  # it did start and say where
    assert OPERATOR_TOKEN not in out, out
    assert "login?token=<your token>" in out, out


@pytest.mark.redis
def test_dashboard_prints_the_token_it_generated(
    ledger: tuple[EmbeddedRedis, LedgerConnection], tmp_path: Path
) -> None:
    """Without a token the dashboard makes one, and then the login link is the only way
    to it: that one is printed, and it works."""
    import httpx

    srv, _ = ledger
    port = free_port()
    log = tmp_path / "dashboard.log"
    env = _farm_env(FARM_REDIS_URL=srv.url)
    with log.open("wb") as fh:
        proc = subprocess.Popen(
            ["farm", "dashboard", "--port", str(port)],
            stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT, env=env,
        )  # fmt: skip
    try:
        link = wait_for(
            lambda: next((w for w in log.read_text().split() if "/login?token=" in w), None),
            60,
            "the login link",
        )
        wait_for(lambda: _answers(port), 60, "the dashboard to answer")
        assert httpx.get(str(link), timeout=5).status_code == 303
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)


def _answers(port: int) -> bool:
    import httpx

    try:
        return httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False
