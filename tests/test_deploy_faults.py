"""Deployment faults, each shown with the real parts it breaks.

Where tests/deploy/ runs the entry point against a stand-in ``farm``, these run
the shipped scripts (docker/farm-entrypoint.sh, docker/farm-healthcheck.sh) with the real
``farm`` of this checkout, a real redis-server and real Blender jobs, so that what a
container would do is what the test sees: a CPU render worker that renders, a worker
whose health check stays green through a Redis outage, a dashboard whose output never
carries a token the operator gave it. The manifests' faults (an image kustomize cannot
rewrite, claims deleted with the namespace, ...) are checked on the files as
kustomize-built or as parsed.
"""

from __future__ import annotations

import contextlib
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
    ROOT,
    free_port,
    start_redis,
    start_worker,
    stop_workers,
    tiny_run,
    verify_checksums,
    wait_for,
)

from farm.broker.embedded_redis import EmbeddedRedis
from farm.local.run import LocalWorker
from farm.scheduler.connection import LedgerConnection, connect
from farm.scheduler.ledger import JobState
from farm.scheduler.submit import submit_run
from farm.storage.layout import read_manifest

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


# --- 6. the smaller ones --------------------------------------------------------------------


def _compose(tmp_path: Path, **extra: str) -> dict:
    """docker/compose.yaml as Docker Compose resolves it (farm_testing's helper)."""
    from farm_testing import compose_config

    return compose_config(tmp_path, **extra)


def test_compose_workers_restart_on_failure_and_a_surplus_gpu_replica_stays_stopped(
    tmp_path: Path,
) -> None:
    """`restart: unless-stopped` restarted a GPU worker replica beyond the box's GPUs
    forever (exit 64, each time to find every GPU taken), while the README says it
    stops. Now the workers restart on failure only, and the surplus replica exits 0,
    which that policy treats as final: shown with the real entry point and a GPU lock
    held by another process, as a running replica holds it."""
    import fcntl

    services = _compose(tmp_path)["services"]
    for name in ("worker", "sim-worker"):
        assert services[name]["restart"] == "on-failure", (name, services[name]["restart"])
    locks = tmp_path / "locks"
    locks.mkdir()
    with (locks / "gpu0.lock").open("w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # the replica on GPU 0
        res = subprocess.run(
            [str(ENTRYPOINT), "worker"],
            env=_farm_env(
                FARM_REDIS_URL="redis://127.0.0.1:1/0",
                FARM_GPU="auto",
                FARM_GPU_COUNT="1",
                FARM_GPU_LOCK_DIR=str(locks),
            ),
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    assert res.returncode == 0, (res.returncode, res.stderr)
    assert "all 1 GPUs are taken" in res.stderr and "this replica stops" in res.stderr


def test_compose_sim_workers_have_a_cpu_limit_that_matches_their_threads(
    tmp_path: Path,
) -> None:
    sim = _compose(tmp_path)["services"]["sim-worker"]
    assert float(sim["deploy"]["resources"]["limits"]["cpus"]) == 4
    assert sim["environment"]["FARM_THREADS"] == "4"
    sized = _compose(tmp_path, FARM_SIM_CPUS="6", FARM_SIM_THREADS="6")["services"]["sim-worker"]
    assert float(sized["deploy"]["resources"]["limits"]["cpus"]) == 6


@pytest.mark.redis
def test_compose_redis_has_a_memory_cap_so_noeviction_applies(tmp_path: Path) -> None:
    """redis.conf says a full Redis refuses writes (noeviction), but with no maxmemory
    (0, no limit) it never is full: it grows until the kernel kills it. The compose
    start command now appends a cap; run that very command's config line through a real
    redis-server and read the cap back."""
    import shutil

    import redis

    redis_svc = _compose(tmp_path)["services"]["redis"]
    # `$$` is compose's escape of `$`, which the container's shell gets.
    script = redis_svc["entrypoint"][-1].replace("$$", "$")
    # The start command up to redis-server: the config file it writes (the memory cap,
    # then the ACL users from the password secrets), here in tmp_path.
    setup = script[: script.index("chown redis")].rstrip().removesuffix("&&")
    assert "> /tmp/redis.conf" in setup and "redis-acl.sh" in setup, script
    secrets = tmp_path / "secrets"
    secrets.mkdir()
    for role in ("admin", "worker", "operator", "submit"):
        (secrets / f"redis_{role}_password").write_text(f"compose-{role}-pw\n")
    setup = (
        setup.replace("/run/secrets/", f"{secrets}/")
        .replace("/usr/local/etc/redis/redis-acl.sh", str(DOCKER / "redis-acl.sh"))
        .replace("/tmp/redis.conf", str(tmp_path / "made.conf"))
    )
    env = {**os.environ, **redis_svc.get("environment", {})}
    made = subprocess.run(["sh", "-c", setup], capture_output=True, text=True, env=env, timeout=30)
    assert made.returncode == 0, made.stderr
    port = free_port()
    # redis.conf as the container mounts it, its /data (the volume) here.
    data = tmp_path / "data"
    data.mkdir()
    static = tmp_path / "static-redis.conf"
    text = (DOCKER / "redis.conf").read_text()
    static.write_text(text.replace("\ndir /data\n", f"\ndir {data}\n"))
    conf = (tmp_path / "made.conf").read_text()
    conf = conf.replace("include /usr/local/etc/redis/redis.conf", f"include {static}")
    # Its data directory here (compose gives `--dir /data`), not the working directory.
    conf += f"port {port}\nbind 127.0.0.1\ndir {data}\n"
    (tmp_path / "redis.conf").write_text(conf)
    server = shutil.which("redis-server")
    if server is None:
        pytest.fail("redis-server is not installed (apt-get install redis-server)")
    proc = subprocess.Popen([server, str(tmp_path / "redis.conf")], stdout=subprocess.DEVNULL)
    try:
        client = redis.Redis(port=port, username="admin", password="compose-admin-pw")

        def up() -> bool:
            try:
                return bool(client.ping())
            except redis.ConnectionError:
                return False

        wait_for(up, 30, "the compose Redis config to start")
        cap = int(client.config_get("maxmemory")["maxmemory"])
        policy = client.config_get("maxmemory-policy")["maxmemory-policy"]
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    assert cap == 3 * 1024**3 and policy == "noeviction", (cap, policy)


def test_compose_needs_no_output_dir_for_an_object_store_root(tmp_path: Path) -> None:
    from farm_testing import COMPOSE, compose_env, run, tool

    env = compose_env(tmp_path, FARM_OUTPUT_ROOT="s3://renders/blanketgen")
    del env["FARM_OUTPUT_DIR"]
    res = run([tool("docker-compose"), "-f", str(COMPOSE), "config", "-q"], env=env)
    assert res.returncode == 0, res.stderr


def test_compose_services_run_with_no_new_privileges(tmp_path: Path) -> None:
    for name, svc in _compose(tmp_path)["services"].items():
        assert "no-new-privileges:true" in svc.get("security_opt", []), name


def test_k8s_pods_mount_no_service_account_token() -> None:
    import yaml

    for path in K8S.rglob("*.yaml"):
        if path.name == "kustomization.yaml":
            continue
        for doc in yaml.safe_load_all(path.read_text()):
            for pod in _pod_specs(doc or {"kind": ""}) if doc else []:
                assert pod.get("automountServiceAccountToken") is False, (
                    f"{path.relative_to(ROOT)} {doc['kind']}/{doc['metadata']}"
                )


def _policies() -> list[dict]:
    return [d for d in _kustomize(K8S) if d["kind"] == "NetworkPolicy"]


def _egress_ports(labels: dict[str, str]) -> set[tuple[str, int]]:
    """(peer kind, port) pairs a pod with ``labels`` may open, under the policies."""
    from farm_testing import selector_matches

    out: set[tuple[str, int]] = set()
    for np in _policies():
        spec = np["spec"]
        if "Egress" not in spec.get("policyTypes", []) or not selector_matches(
            spec["podSelector"], labels
        ):
            continue
        for rule in spec.get("egress", []):
            for peer in rule.get("to", [{"any": True}]):
                kind = next(iter(peer))
                if kind == "podSelector":
                    kind = f"pod:{peer['podSelector']['matchLabels'].get('app.kubernetes.io/name')}"
                elif "podSelector" in peer:
                    kind = f"dns:{peer['podSelector']['matchLabels'].get('k8s-app')}"
                for port in rule.get("ports", [{"port": 0}]):
                    out.add((kind, int(port["port"])))
    return out


def test_k8s_egress_is_only_redis_dns_and_the_object_store() -> None:
    deny = [
        np for np in _policies()
        if np["spec"]["podSelector"] == {} and np["spec"].get("policyTypes") == ["Egress"]
        and not np["spec"].get("egress")
    ]  # fmt: skip
    assert deny, "no default-deny egress NetworkPolicy"
    farm = {"app.kubernetes.io/part-of": "blanketgen-farm"}
    expected = {
        ("pod:farm-redis", 6379),
        ("dns:kube-dns", 53),
        ("ipBlock", 443),
    }
    for name in ("farm-worker", "farm-sim-workers", "farm-dashboard", "farm-submit"):
        assert _egress_ports({**farm, "app.kubernetes.io/name": name}) == expected, name
    for name in ("farm-redis", "farm-data-loader"):
        assert _egress_ports({**farm, "app.kubernetes.io/name": name}) == set(), name


def test_prometheus_scrapes_the_port_compose_publishes(tmp_path: Path) -> None:
    import yaml

    (job,) = [
        j
        for j in yaml.safe_load((ROOT / "deploy/monitoring/prometheus.yml").read_text())[
            "scrape_configs"
        ]
    ]
    targets = [t for sc in job["static_configs"] for t in sc["targets"]]
    (published,) = _compose(tmp_path)["services"]["dashboard"]["ports"]
    assert targets == [f"{published['host_ip']}:{published['published']}"], (targets, published)


def test_monitoring_readme_names_every_stage() -> None:
    """The stage histogram's `stage` label takes every stage of the worker's timings."""
    from farm.operator.metrics import STAGES

    readme = (ROOT / "deploy/monitoring/README.md").read_text()
    row = next(line for line in readme.splitlines() if line.startswith("| `farm_stage_seconds`"))
    missing = [s for s in STAGES if s not in row]
    assert not missing, f"deploy/monitoring/README.md's stage list leaves out {missing}"


def test_every_imported_distribution_is_declared() -> None:
    """Each third-party module that farm/ and blender_jobs/ import belongs to a
    distribution pyproject.toml declares (psutil was imported and not declared)."""
    import ast
    import importlib.metadata
    import re
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    declared = {
        re.split(r"[<>=!~\[; ]", d, maxsplit=1)[0].lower().replace("_", "-")
        for d in project["dependencies"]
    }
    dists = importlib.metadata.packages_distributions()
    ours = {"farm", "blender_jobs"}
    missing: dict[str, str] = {}
    for folder in ("farm", "blender_jobs"):
        for path in (ROOT / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                names = []
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                for name in names:
                    top = name.split(".")[0]
                    if top in ours or top in sys.stdlib_module_names or top not in dists:
                        continue
                    if not {d.lower().replace("_", "-") for d in dists[top]} & declared:
                        missing[top] = str(path.relative_to(ROOT))
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"


def test_dockerignore_keeps_secrets_out_of_the_build_context() -> None:
    """Both images build from the repository root: docker/secrets (the Redis password,
    the dashboard token, S3 keys), docker/.env and docker/export must not be sent."""
    import fnmatch

    patterns = [
        p.strip().lstrip("/").rstrip("/")
        for p in (ROOT / ".dockerignore").read_text().splitlines()
        if p.strip() and not p.startswith("#")
    ]
    for path in ("docker/secrets/redis_password", "docker/.env", "docker/export/x.json"):
        parts = path.split("/")
        prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
        assert any(fnmatch.fnmatch(pre, pat) for pre in prefixes for pat in patterns), path


SETUP_STUB_PYTHON = """#!{python}
# Stand-in for .venv/bin/python: records each call. `-c CODE` (the CPU-torch check)
# succeeds once a torch install succeeded; `pip install torch==X+cpu` fails when
# STUB_NO_LOCAL_WHEEL is set (no local CPU wheel), as pip does when no index has it.
import json, os, sys
args = sys.argv[1:]
with open(os.environ["STUB_LOG"], "a") as log:
    log.write(json.dumps(args) + "\\n")
marker = os.environ["STUB_LOG"] + ".torch"
if args[:1] == ["-c"]:
    sys.exit(0 if os.path.exists(marker) else 1)
if args[:3] == ["-m", "pip", "install"]:
    torch = [a for a in args if a.startswith("torch==")]
    if torch:
        if torch[0].endswith("+cpu") and os.environ.get("STUB_NO_LOCAL_WHEEL"):
            sys.exit(1)
        open(marker, "w").close()
"""


def _run_setup(tmp_path: Path, **extra: str) -> tuple[subprocess.CompletedProcess[str], list]:
    """scripts/setup.sh in a copy of the checkout whose .venv/bin/python is the stub,
    with every Debian package reported installed (so that nothing is apt-installed)."""
    import json
    import shutil

    root = tmp_path / "checkout"
    (root / "scripts").mkdir(parents=True)
    shutil.copy(ROOT / "scripts" / "setup.sh", root / "scripts" / "setup.sh")
    venv_bin = root / ".venv" / "bin"
    venv_bin.mkdir(parents=True)
    (venv_bin / "python").write_text(SETUP_STUB_PYTHON.format(python=sys.executable))
    (venv_bin / "python").chmod(0o755)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "dpkg").write_text("#!/bin/sh\nexit 0\n")
    (bin_dir / "dpkg").chmod(0o755)
    log = tmp_path / "calls.jsonl"
    env = {
        "PATH": os.pathsep.join([str(bin_dir), os.environ.get("PATH", "/usr/bin:/bin")]),
        "HOME": str(tmp_path),
        "STUB_LOG": str(log),
        **extra,
    }
    res = subprocess.run(
        ["bash", str(root / "scripts" / "setup.sh")],
        env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    calls = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    return res, [c[3:] for c in calls if c[:3] == ["-m", "pip", "install"]]


def test_setup_sh_takes_the_local_cpu_wheel_first(tmp_path: Path) -> None:
    """Where a CPU wheel is at hand (pip's find-links, as on this machine), setup.sh
    installs it by its `+cpu` label, which PyPI's CUDA build never matches."""
    res, installs = _run_setup(tmp_path)
    assert res.returncode == 0, res.stderr
    torch = [i for i in installs if any(a.startswith("torch==") for a in i)]
    assert torch == [["-q", "torch==2.13.0+cpu"]], installs
    assert installs[-1] == ["-q", "-e", ".[test]"], installs


def test_setup_sh_falls_back_to_pytorchs_cpu_index(tmp_path: Path) -> None:
    """Without a local CPU wheel, setup.sh used to install `torch==2.13.0` from PyPI: the
    CUDA build, gigabytes the farm never uses, contrary to the README. Now it asks
    PyTorch's CPU index."""
    res, installs = _run_setup(tmp_path, STUB_NO_LOCAL_WHEEL="1")
    assert res.returncode == 0, res.stderr
    torch = [i for i in installs if any(a.startswith("torch==") for a in i)]
    assert torch[-1] == [
        "-q", "torch==2.13.0", "--index-url", "https://download.pytorch.org/whl/cpu"
    ], installs  # fmt: skip
    # Never the bare pin against PyPI alone.
    assert not [i for i in torch if i == ["-q", "torch==2.13.0"]], installs


def test_setup_sh_pins_the_projects_torch(tmp_path: Path) -> None:
    import re
    import tomllib

    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    (pin,) = [d for d in deps if d.startswith("torch==")]
    setup = (ROOT / "scripts" / "setup.sh").read_text()
    assert re.search(rf"^TORCH_VERSION={re.escape(pin.removeprefix('torch=='))}$", setup, re.M)


def test_the_local_cpu_wheel_resolves_here(tmp_path: Path) -> None:
    """On a machine with a CPU wheel in pip's find-links (this one), `torch==2.13.0+cpu`
    resolves to that file: setup.sh's first choice works without a network."""
    import json

    wheels = [
        w
        for d in os.environ.get("PIP_FIND_LINKS", "").split()
        for w in (Path(d).glob("torch-*+cpu-*.whl") if Path(d).is_dir() else [])
    ]
    if not wheels:
        pytest.skip("no local CPU wheel of torch in PIP_FIND_LINKS on this machine")
    report = tmp_path / "report.json"
    res = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--dry-run", "--no-deps", "--ignore-installed",
         "-q", "--report", str(report), "torch==2.13.0+cpu"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    (item,) = json.loads(report.read_text())["install"]
    assert item["metadata"]["version"] == "2.13.0+cpu"
    assert item["download_info"]["url"].startswith("file://"), item["download_info"]["url"]


def _job_thread_peak(
    conn: LedgerConnection, url: str, sample_root, tmp_path: Path, run_name: str, threads: int
) -> int:
    """The most threads any Blender job process of a real ``farm worker --threads N``
    had at once while it simulated and rendered one tiny job (psutil, polled)."""
    import psutil

    from farm.local.run import start_local_worker

    out = tmp_path / f"out-{run_name}"
    run = tiny_run(run_name, sample_root.dataset_root, sample_root.smpl_dir, out, sequences=(SOLO,))
    submit_run(conn.ledger, run, conn.publisher)
    work = tmp_path / f"work-{run_name}"
    w = start_local_worker(
        url, f"threads-{run_name}", FAST, tmp_path / "logs", threads=threads, work_dir=work
    )
    peak = 0
    try:
        deadline = time.monotonic() + 300
        while conn.ledger.state(_job(run_name)) is not JobState.SUCCEEDED:
            assert time.monotonic() < deadline, f"no result (log {w.log_path})"
            assert w.proc.poll() is None, _log(w)
            for p in psutil.process_iter(["cmdline"]):
                cmd = p.info.get("cmdline") or []
                if "blender_jobs" in cmd and any(str(work) in c for c in cmd):
                    with contextlib.suppress(psutil.Error):
                        peak = max(peak, p.num_threads())
            time.sleep(0.02)
    finally:
        stop_workers(w)
    assert peak, f"no Blender job process of {run_name} was seen"
    return peak


@pytest.mark.slow
@pytest.mark.redis
@pytest.mark.blender
def test_worker_threads_cap_the_blender_process_not_only_cycles(
    sample_root, ledger: tuple[EmbeddedRedis, LedgerConnection], tmp_path: Path
) -> None:
    """`farm worker --threads 1` set Cycles' render threads only: the cloth solver
    (Blender's TBB task scheduler) and the BLAS/torch pools of the job's inputs still
    sized themselves from every CPU of the box, so a simulation worker took more than
    its share. Measured on the real Blender process: capped, it runs fewer threads than
    uncapped; and at most a handful (main, Python's helper threads), with no pool
    beyond one thread. Needs a machine with at least 2 CPUs to show a difference."""
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one CPU: no pool is bigger than one thread anyway")
    srv, conn = ledger
    free = _job_thread_peak(conn, srv.url, sample_root, tmp_path, "free", 0)
    capped = _job_thread_peak(conn, srv.url, sample_root, tmp_path, "capped", 1)
    print(f"Blender job threads: {free} uncapped, {capped} with --threads 1")
    assert capped < free, (capped, free)
