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
from farm_testing import (
    FAST,
    free_port,
    start_redis,
    start_worker,
    stop_workers,
    tiny_run,
    wait_for,
)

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


# --- 2. a Redis outage: the worker stays live, shows degraded, and its job completes -------

#: How long Redis is away: longer than the old 120 s health file limit by far.
OUTAGE_S = 180.0


def _healthcheck(heartbeat: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "FARM_HEARTBEAT_FILE": str(heartbeat)}
    return subprocess.run(
        [str(HEALTHCHECK), *args], env=env, capture_output=True, text=True, timeout=30
    )


@pytest.mark.slow
@pytest.mark.redis
@pytest.mark.blender
def test_a_redis_outage_keeps_the_worker_live_and_its_render_completes(
    sample_root, tmp_path: Path
) -> None:
    """Redis stopped for three minutes under a rendering worker: the shipped health check
    (the compose HEALTHCHECK and the Kubernetes liveness probe) passes at every poll, the
    readiness check (--ready) reports the worker degraded while Redis is away and ready
    once it is back (restarted on its append-only file), and the job completes in its
    first attempt with the video whole. The health file used to be touched only after a
    ledger heartbeat, so liveness failed after 120 s and an orchestrator restarted every
    worker mid-render.

    The lease is longer than the outage so that a render that ends while Redis is away
    is recorded when it is back (``_patient``) rather than rendered again: the point is
    the health check and that the job survives, not the re-render path."""
    import shutil

    heartbeat = tmp_path / "farm-heartbeat"
    settings = FAST.model_copy(
        update={"heartbeat_file": str(heartbeat), "lease_s": OUTAGE_S + 120.0}
    )
    debian = shutil.which("redis-server")
    srv = start_redis(tmp_path / "redis", **({"executable": debian} if debian else {}))
    conn = connect(srv.url, settings=settings)
    out = tmp_path / "out"
    run = tiny_run(
        "outage", sample_root.dataset_root, sample_root.smpl_dir, out,
        sequences=(SOLO,), frame_limit=8,
    )  # fmt: skip
    job = _job("outage")
    submit_run(conn.ledger, run, conn.publisher)
    w = start_worker(srv.url, "outage-w", settings, tmp_path / "logs")
    live_failures: list[str] = []
    degraded_seen: list[str] = []
    try:
        wait_for(
            lambda: (r := conn.ledger.job(job)) and r.state is JobState.RUNNING
            and r.frames_done >= 1,
            300, f"the first frame (log {w.log_path})", poll=0.1,
        )  # fmt: skip
        assert _healthcheck(heartbeat, "--ready").returncode == 0
        srv.stop()
        down_until = time.monotonic() + OUTAGE_S
        while time.monotonic() < down_until:
            assert w.proc.poll() is None, f"the worker exited:\n{_log(w)}"
            live = _healthcheck(heartbeat)
            if live.returncode != 0:
                live_failures.append(live.stderr.strip())
            ready = _healthcheck(heartbeat, "--ready")
            if ready.returncode != 0:
                degraded_seen.append(ready.stderr.strip())
            time.sleep(3)
        assert (srv.data_dir / "appendonly.aof").exists() or any(
            srv.data_dir.glob("appendonlydir/*")
        ), "Redis runs without its append-only file"
        srv.start()
        done = wait_for(
            lambda: (r := conn.ledger.job(job)) and r.terminal and r,
            300, f"the job after the outage (log {w.log_path})",
        )  # fmt: skip
        wait_for(
            lambda: _healthcheck(heartbeat, "--ready").returncode == 0,
            60, "the worker to be ready again",
        )  # fmt: skip
        assert _healthcheck(heartbeat).returncode == 0
        attempts = conn.ledger.attempts(job)
    finally:
        stop_workers(w)
        conn.close()
        srv.close()
    assert not live_failures, live_failures[:3]
    assert degraded_seen and "degraded redis-unreachable" in degraded_seen[-1], degraded_seen[-3:]
    assert done.state is JobState.SUCCEEDED, _log(w)  # type: ignore[union-attr]
    assert len(attempts) == 1 and attempts[0].outcome == "succeeded", attempts
    video = _video(out)
    assert verify_checksums(video) == [] and len(read_manifest(video).frames) == 8


# --- 3. the README's image override reaches every pod, the submit Job's too ---------------

REGISTRY = "registry.example.org"


def _kustomize(folder: Path) -> list[dict]:
    """``kubectl kustomize`` (kustomize built into kubectl) of a folder, as documents."""
    import shutil

    import yaml

    kubectl = shutil.which("kubectl")
    if kubectl is None:
        pytest.fail("kubectl is not installed (apt-get install kubectl): it builds the manifests")
    res = subprocess.run(
        [kubectl, "kustomize", str(folder)], capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, f"kubectl kustomize {folder}: {res.stderr}"
    return [d for d in yaml.safe_load_all(res.stdout) if d]


def _pod_specs(doc: dict) -> list[dict]:
    spec = doc.get("spec", {})
    if doc["kind"] == "CronJob":
        return [spec["jobTemplate"]["spec"]["template"]["spec"]]
    if "template" in spec:
        return [spec["template"]["spec"]]
    return [spec] if doc["kind"] == "Pod" else []


def test_kustomize_set_image_reaches_the_submit_job(tmp_path: Path) -> None:
    """`kustomize edit set image blanketgen-farm/...=registry/...` (the README's step
    before `kubectl apply -k`) writes an `images:` list into kustomization.yaml; every
    farm container of the build, the submit Job's template included, must then pull from
    the registry. The submit Job used to be a file outside the kustomization, which went
    on pulling the unqualified name (no such image on a cluster that pulls from a
    registry)."""
    import shutil

    import yaml

    k8s = tmp_path / "k8s"
    shutil.copytree(K8S, k8s)
    kust_file = k8s / "kustomization.yaml"
    kust = yaml.safe_load(kust_file.read_text())
    # What `kustomize edit set image OLD=NEW:TAG` records, field for field.
    kust["images"] = [
        {"name": f"blanketgen-farm/{n}", "newName": f"{REGISTRY}/blanketgen-farm/{n}",
         "newTag": "0.1.0"}
        for n in ("worker", "control")
    ]  # fmt: skip
    kust_file.write_text(yaml.safe_dump(kust, sort_keys=False))
    images: dict[str, list[str]] = {}
    for doc in _kustomize(k8s):
        for pod in _pod_specs(doc):
            for c in [*pod.get("initContainers", []), *pod["containers"]]:
                images.setdefault(f"{doc['kind']}/{doc['metadata']['name']}", []).append(c["image"])
    farm = {k: v for k, v in images.items() if any("blanketgen-farm/" in i for i in v)}
    assert "CronJob/farm-submit" in farm, f"no submit Job template in the build: {sorted(images)}"
    for where, used in farm.items():
        for image in used:
            assert image.startswith(f"{REGISTRY}/blanketgen-farm/"), f"{where} pulls {image}"
    # Nothing else in deploy/k8s names a farm image that the build would not rewrite.
    outside = [
        p.relative_to(K8S)
        for p in K8S.rglob("*.yaml")
        if p.parent != K8S
        and "blanketgen-farm/" in p.read_text().split("image:", 1)[-1][:80]
        and "image:" in p.read_text()
    ]
    assert not outside, f"manifests outside the kustomization with a farm image: {outside}"


# --- 5. tearing the farm down keeps its data ------------------------------------------------


def test_kubectl_delete_k_keeps_the_namespace_and_the_claims() -> None:
    """What `kubectl delete -k deploy/k8s` deletes is what `kubectl kustomize deploy/k8s`
    builds. With the Namespace in it, that was the namespace and every claim in it (the
    outputs, the dataset, the ledger). Now the farm's build has no Namespace and no
    claim, Redis' StatefulSet keeps its claim when deleted, the data's own
    kustomization has the namespace and the claims, and the README warns."""
    import re

    farm = _kustomize(K8S)
    kinds = {(d["kind"], d["metadata"]["name"]) for d in farm}
    assert not {k for k in kinds if k[0] in ("Namespace", "PersistentVolumeClaim")}, kinds
    (redis,) = [d for d in farm if d["kind"] == "StatefulSet"]
    policy = redis["spec"].get("persistentVolumeClaimRetentionPolicy", {})
    assert policy == {"whenDeleted": "Retain", "whenScaled": "Retain"}, policy
    data = {(d["kind"], d["metadata"]["name"]) for d in _kustomize(K8S / "data")}
    assert {
        ("Namespace", "blanketgen-farm"),
        ("PersistentVolumeClaim", "farm-data"),
        ("PersistentVolumeClaim", "farm-output"),
    } <= data, data
    # Every claim a farm pod mounts is one the data kustomization (or Redis' template) has.
    mounted = {
        v["persistentVolumeClaim"]["claimName"]
        for d in farm
        for pod in _pod_specs(d)
        for v in pod.get("volumes", [])
        if "persistentVolumeClaim" in v
    }
    assert mounted <= {n for k, n in data if k == "PersistentVolumeClaim"}, mounted
    readme = (ROOT / "README.md").read_text()
    assert "kubectl apply -k deploy/k8s/data" in readme
    assert re.search(r"\*\*Warning:\*\*[^\n]*kubectl delete -k deploy/k8s/data", readme)
    assert "Retain" in (K8S / "data" / "storage.yaml").read_text()


def test_namespace_enforces_the_restricted_pod_security_profile() -> None:
    """Pod Security Admission labels: every farm pod meets `restricted`, so enforce it."""
    import yaml

    ns = yaml.safe_load((K8S / "data" / "namespace.yaml").read_text())
    labels = ns["metadata"]["labels"]
    for mode in ("enforce", "audit", "warn"):
        assert labels.get(f"pod-security.kubernetes.io/{mode}") == "restricted", labels
