"""The images' entry point and health check, run for real with a stand-in ``farm``: the
Redis URL built from a secret file, GPU claiming per replica, the worker stages the
compose and Kubernetes settings start, SIGTERM reaching farm, the heartbeat age.
"""

from __future__ import annotations

import os
import shlex
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
from deploy_testing import DOCKER, ENTRYPOINT, HEALTHCHECK, dockerfile_instructions
from farm_testing import compose_config, run
from k8s_testing import k8s_object, pod_spec
from stub_farm import Stub, assert_not_in_argv, start, stop

#: Distinctive, so that a leak anywhere in argv is found by a substring search, with
#: the characters that must be percent-encoded in a URL.
ENTRY_PASSWORD = "Entry-Pw-7Zq9 p@ss/w:rd %"


def test_entrypoint_builds_the_redis_url_from_a_secret_file(tmp_path: Path, stub: Stub) -> None:
    secret = tmp_path / "redis_password"
    secret.write_text(ENTRY_PASSWORD + "\n")
    env = stub.env(
        FARM_REDIS_HOST="redis",
        FARM_REDIS_PASSWORD_FILE=str(secret),
        FARM_DEVICE="cuda",
        FARM_GPU="1",
        STUB_EXIT_AT_ONCE="1",
    )
    result = run([str(ENTRYPOINT), "worker"], env=env)
    assert result.returncode == 0, result.stderr
    (rec,) = stub.records()
    assert rec["argv"] == [
        "worker",
        "--stages",
        "all",
        "--device",
        "cuda",
        "--gpu",
        "1",
        "--work-dir",
        "/tmp/farm-work",
    ]
    # The URL, password percent-encoded, reaches farm in the environment only.
    assert (
        rec["env"]["FARM_REDIS_URL"]
        == "redis://:Entry-Pw-7Zq9%20p%40ss%2Fw%3Ard%20%25@redis:6379/0"
    )
    assert_not_in_argv([rec], ENTRY_PASSWORD)
    # The password itself and the file variable are not handed on.
    assert "FARM_REDIS_PASSWORD" not in rec["env"]
    assert "FARM_REDIS_PASSWORD_FILE" not in rec["env"]
    assert ENTRY_PASSWORD not in result.stderr, "the entry point logged the password"


def test_entrypoint_passes_other_commands_to_farm(tmp_path: Path, stub: Stub) -> None:
    token = tmp_path / "token"
    token.write_text("tok123")
    url_file = tmp_path / "redis_url"
    url = "redis://:Url-Pw-4Kx8@redis:6379/0"
    url_file.write_text(url)
    env = stub.env(
        FARM_REDIS_URL_FILE=str(url_file),
        FARM_DASHBOARD_TOKEN_FILE=str(token),
        STUB_EXIT_AT_ONCE="1",
    )
    assert run([str(ENTRYPOINT), "dashboard"], env=env).returncode == 0
    assert run([str(ENTRYPOINT), "status", "--json"], env=env).returncode == 0
    dashboard, status = sorted(stub.records(), key=lambda r: r["argv"][0])
    assert dashboard["argv"] == ["dashboard", "--host", "0.0.0.0", "--port", "8080"]
    assert dashboard["env"]["FARM_DASHBOARD_TOKEN"] == "tok123"
    assert status["argv"] == ["status", "--json"]
    for rec in (dashboard, status):
        assert rec["env"]["FARM_REDIS_URL"] == url
        assert "FARM_REDIS_URL_FILE" not in rec["env"]
    assert_not_in_argv([dashboard, status], "Url-Pw-4Kx8", "tok123")


@pytest.mark.parametrize(
    ("env", "message"),
    [
        ({}, "no Redis: set FARM_REDIS_URL"),
        (
            {"FARM_REDIS_URL": "redis://x", "FARM_REDIS_URL_FILE": "/etc/hostname"},
            "both FARM_REDIS_URL and FARM_REDIS_URL_FILE are set",
        ),
        (
            {"FARM_REDIS_PASSWORD_FILE": "/nonexistent/pw", "FARM_REDIS_HOST": "r"},
            "/nonexistent/pw",
        ),
        (
            {"FARM_REDIS_URL": "redis://x", "FARM_GPU": "auto", "FARM_GPU_COUNT": "two"},
            "FARM_GPU_COUNT must be a whole number, got 'two'",
        ),
        (
            {"FARM_REDIS_URL": "redis://x", "FARM_WORKER_STAGES": "cloth"},
            "FARM_WORKER_STAGES must be all, simulate or render, got 'cloth'",
        ),
        (
            {"FARM_REDIS_URL": "redis://x", "FARM_WORKER_STAGES": "simulate", "FARM_THREADS": "4c"},
            "FARM_THREADS must be a whole number, got '4c'",
        ),
        (
            {"FARM_REDIS_URL": "redis://x", "FARM_CONCURRENCY": "0"},
            "FARM_CONCURRENCY must be a whole number >= 1, got '0'",
        ),
    ],
    ids=[
        "no-redis", "both-set", "missing-file", "bad-count", "bad-stages", "bad-threads",
        "bad-concurrency",
    ],
)  # fmt: skip
def test_entrypoint_refuses_bad_settings_clearly(
    stub: Stub, env: dict[str, str], message: str
) -> None:
    result = run([str(ENTRYPOINT), "worker"], env=stub.env(**env))
    assert result.returncode == 64
    assert message in result.stderr
    assert not stub.records(), "farm must not start on bad settings"


def test_entrypoint_gives_each_replica_its_own_gpu(tmp_path: Path, stub: Stub) -> None:
    """Two GPUs, three replicas: two run on distinct GPUs, the third is refused; a
    stopped replica's GPU is free again for the next one."""
    env = stub.env(
        FARM_REDIS_URL="redis://redis:6379/0",
        FARM_GPU="auto",
        FARM_GPU_COUNT="2",
        FARM_GPU_LOCK_DIR=str(tmp_path / "locks"),
    )
    procs: list[subprocess.Popen[str]] = []
    try:
        procs.append(start([str(ENTRYPOINT), "worker"], env))
        stub.wait_for_records(1)
        procs.append(start([str(ENTRYPOINT), "worker"], env))
        stub.wait_for_records(2)
        # The entry point execs farm: a record's pid is the replica's pid.
        gpu_of = {
            pid: rec["env"]["CUDA_VISIBLE_DEVICES"] for pid, rec in stub.records_by_pid().items()
        }
        assert sorted(gpu_of.values()) == ["0", "1"]
        for rec in stub.records():
            gpu = rec["argv"][rec["argv"].index("--gpu") + 1]
            assert gpu == "0", "the claimed GPU is the only one visible"
        third = run([str(ENTRYPOINT), "worker"], env=env)
        # 0: final under compose's `restart: on-failure` (a surplus replica stops).
        assert third.returncode == 0
        assert "all 2 GPUs are taken" in third.stderr
        # Kill the replica on GPU 0 outright: its lock goes with the process.
        victim = next(p for p in procs if gpu_of[p.pid] == "0")
        victim.kill()
        victim.wait(timeout=10)
        procs.append(start([str(ENTRYPOINT), "worker"], env))
        stub.wait_for_records(3)
        assert stub.records_by_pid()[procs[-1].pid]["env"]["CUDA_VISIBLE_DEVICES"] == "0"
    finally:
        for proc in procs:
            stop(proc)


def test_entrypoint_simulation_worker_needs_no_gpu(stub: Stub) -> None:
    """FARM_WORKER_STAGES=simulate: `--device cpu` whatever FARM_DEVICE says, no --gpu,
    no GPU claimed (with no GPU counted, a claim would be refused) and none visible."""
    env = stub.env(
        FARM_REDIS_URL="redis://redis:6379/0",
        FARM_WORKER_STAGES="simulate",
        FARM_DEVICE="optix",
        FARM_GPU="auto",
        FARM_GPU_COUNT="0",
        FARM_THREADS="6",
        CUDA_VISIBLE_DEVICES="3",
        STUB_EXIT_AT_ONCE="1",
    )
    result = run([str(ENTRYPOINT), "worker", "--loglevel", "DEBUG"], env=env)
    assert result.returncode == 0, result.stderr
    (rec,) = stub.records()
    assert rec["argv"] == [
        "worker",
        "--stages",
        "simulate",
        "--device",
        "cpu",
        "--work-dir",
        "/tmp/farm-work",
        "--threads",
        "6",
        "--loglevel",
        "DEBUG",
    ]
    assert rec["env"]["CUDA_VISIBLE_DEVICES"] == ""
    assert "FARM_GPU_CLAIMED" not in rec["env"]


def test_entrypoint_render_worker_passes_its_stage(stub: Stub) -> None:
    env = stub.env(
        FARM_REDIS_URL="redis://redis:6379/0",
        FARM_WORKER_STAGES="render",
        FARM_DEVICE="cuda",
        FARM_GPU="1",
        FARM_CONCURRENCY="2",
        STUB_EXIT_AT_ONCE="1",
    )
    assert run([str(ENTRYPOINT), "worker"], env=env).returncode == 0
    (rec,) = stub.records()
    assert rec["argv"] == [
        "worker",
        "--stages",
        "render",
        "--device",
        "cuda",
        "--gpu",
        "1",
        "--work-dir",
        "/tmp/farm-work",
        "--concurrency",
        "2",
    ]


def image_env(dockerfile: Path) -> dict[str, str]:
    """The variables a Dockerfile's ENV instructions set (PATH and ${...} ones left out)."""
    env = {}
    for word, rest in dockerfile_instructions(dockerfile):
        if word == "ENV":
            for item in shlex.split(rest):
                name, _, value = item.partition("=")
                if name != "PATH" and "$" not in value:
                    env[name] = value
    return env


def entrypoint_record(
    tmp_path: Path, stub: Stub, label: str, settings: dict[str, str]
) -> dict[str, Any]:
    """What the worker image's entry point starts for a deployment's worker settings
    (the image's ENV, then ``settings`` over it), secret file paths replaced here."""
    here = tmp_path / label
    here.mkdir()
    password = here / "redis_password"
    password.write_text("pw\n")
    env = {**image_env(DOCKER / "worker.Dockerfile"), **settings}
    env.update(
        FARM_REDIS_PASSWORD_FILE=str(password),
        FARM_GPU_LOCK_DIR=str(here / "locks"),
        FARM_GPU_COUNT="1",
        STUB_EXIT_AT_ONCE="1",
    )
    recorder = Stub(stub.bin_dir, here / "farm-run")
    result = run([str(ENTRYPOINT), "worker"], env=recorder.env(**env))
    assert result.returncode == 0, result.stderr
    (rec,) = recorder.records()
    return rec


def test_compose_workers_start_their_stages(tmp_path: Path, stub: Stub) -> None:
    """Each compose worker service, through the image's entry point."""
    services = compose_config(tmp_path)["services"]
    sim = entrypoint_record(tmp_path, stub, "sim", services["sim-worker"]["environment"])
    assert sim["argv"] == [
        "worker",
        "--stages",
        "simulate",
        "--device",
        "cpu",
        "--work-dir",
        "/tmp/farm-work",
        "--threads",
        "4",
    ]
    gpu = entrypoint_record(tmp_path, stub, "gpu", services["worker"]["environment"])
    assert gpu["argv"] == [
        "worker",
        "--stages",
        "render",
        "--device",
        "optix",
        "--gpu",
        "0",
        "--work-dir",
        "/tmp/farm-work",
    ]
    assert gpu["env"]["CUDA_VISIBLE_DEVICES"] == "0", "the claimed GPU"


def k8s_worker_env(name: str) -> dict[str, str]:
    """A worker Deployment's environment: farm-settings, then the container's own
    (a resourceFieldRef resolved as the kubelet does, for a whole number of CPUs)."""
    (container,) = pod_spec("Deployment", name)["containers"]
    env = dict(k8s_object("ConfigMap", "farm-settings")["data"])
    for item in container.get("env", []):
        if "value" in item:
            env[item["name"]] = str(item["value"])
        else:
            ref = item["valueFrom"]["resourceFieldRef"]
            section, _, resource = ref["resource"].partition(".")
            env[item["name"]] = str(container["resources"][section][resource])
    return env


def test_k8s_workers_start_their_stages(tmp_path: Path, stub: Stub) -> None:
    sim = entrypoint_record(tmp_path, stub, "sim", k8s_worker_env("farm-sim-workers"))
    limit = pod_spec("Deployment", "farm-sim-workers")["containers"][0]["resources"]["limits"]
    assert sim["argv"] == [
        "worker",
        "--stages",
        "simulate",
        "--device",
        "cpu",
        "--work-dir",
        "/tmp/farm-work",
        "--threads",
        str(limit["cpu"]),
    ]
    gpu = entrypoint_record(tmp_path, stub, "gpu", k8s_worker_env("farm-worker"))
    assert gpu["argv"][:7] == ["worker", "--stages", "render", "--device", "optix", "--gpu", "0"]


def test_entrypoint_worker_hands_sigterm_to_farm(stub: Stub) -> None:
    """The entry point execs farm, so the runtime's SIGTERM (through tini) reaches it."""
    env = stub.env(FARM_REDIS_URL="redis://redis:6379/0")
    proc = start([str(ENTRYPOINT), "worker"], env)
    try:
        stub.wait_for_records(1)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert list(stub.out.parent.glob(f"{stub.out.name}.{proc.pid}.term")), (
            "farm was not the process"
        )
    finally:
        stop(proc)


def test_healthcheck_reads_the_heartbeat_age(tmp_path: Path) -> None:
    beat = tmp_path / "heartbeat"
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "FARM_HEARTBEAT_FILE": str(beat)}
    missing = run([str(HEALTHCHECK)], env=env)
    assert missing.returncode == 1 and "no heartbeat file" in missing.stderr
    beat.touch()
    assert run([str(HEALTHCHECK), "120"], env=env).returncode == 0
    old = time.time() - 300
    os.utime(beat, (old, old))
    stale = run([str(HEALTHCHECK), "120"], env=env)
    assert stale.returncode == 1 and "old (limit 120s)" in stale.stderr
    assert run([str(HEALTHCHECK), "600"], env=env).returncode == 0
    assert run([str(HEALTHCHECK), "soon"], env=env).returncode == 2
