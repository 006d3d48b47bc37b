"""docker/compose.yaml as Docker Compose itself resolves it (``docker-compose config``,
no engine) and against the compose specification's JSON schema: Redis, the dashboard,
the GPU and simulation workers, the CPU-only override, shared paths and settings.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from deploy_testing import DOCKER
from farm_testing import COMPOSE, compose_config, compose_env, run, tool


def test_compose_file_matches_the_compose_spec_schema() -> None:
    result = run(
        [tool("check-jsonschema"), "--builtin-schema", "vendor.compose-spec", str(COMPOSE)]
    )
    assert result.returncode == 0, result.stdout + result.stderr


def test_compose_schema_check_really_checks(tmp_path: Path) -> None:
    bad = tmp_path / "compose.yaml"
    bad.write_text("services:\n  worker:\n    image: x\n    gpu_count: 1\n")
    result = run([tool("check-jsonschema"), "--builtin-schema", "vendor.compose-spec", str(bad)])
    assert result.returncode != 0


def test_compose_requires_the_data_paths(tmp_path: Path) -> None:
    env = compose_env(tmp_path)
    del env["FARM_DATASET_DIR"]
    result = run([tool("docker-compose"), "-f", str(COMPOSE), "config", "-q"], env=env)
    assert result.returncode != 0
    assert "FARM_DATASET_DIR" in result.stderr and "3DPW root" in result.stderr


def test_compose_redis_is_persistent_and_guarded(compose: dict[str, Any]) -> None:
    redis = compose["services"]["redis"]
    assert re.fullmatch(r"redis:7(\.\d+)*(-\w+)?", redis["image"]), redis["image"]
    # Every role's password: Redis writes its ACL users from them.
    assert [s["source"] for s in redis["secrets"]] == [
        f"redis_{role}_password" for role in ("admin", "worker", "operator", "submit")
    ]
    assert {(v["type"], v["source"], v["target"]) for v in redis["volumes"]} == {
        ("volume", "redis-data", "/data")
    }
    assert [c["target"] for c in redis["configs"]] == [
        "/usr/local/etc/redis/redis.conf",
        "/usr/local/etc/redis/redis-acl.sh",
    ]
    assert Path(compose["configs"]["redis_conf"]["file"]) == DOCKER / "redis.conf"
    script = " ".join(redis["entrypoint"])
    assert "include /usr/local/etc/redis/redis.conf" in script
    assert "redis-acl.sh" in script and "/run/secrets/redis_worker_password" in script
    assert "requirepass" not in script
    # The official entry point drops root before redis-server runs.
    assert "exec docker-entrypoint.sh redis-server" in script
    assert [p["host_ip"] for p in redis["ports"]] == ["127.0.0.1"]
    assert "redis-data" in compose["volumes"]


def test_compose_dashboard_is_bound_as_configured(tmp_path: Path, compose: dict[str, Any]) -> None:
    dashboard = compose["services"]["dashboard"]
    assert dashboard["image"].startswith("blanketgen-farm/control:")
    (port,) = dashboard["ports"]
    assert (port["host_ip"], port["published"], port["target"]) == ("127.0.0.1", "8080", 8080)
    assert dashboard["environment"]["FARM_DASHBOARD_TOKEN_FILE"] == "/run/secrets/dashboard_token"
    assert "dashboard_token" in [s["source"] for s in dashboard["secrets"]]
    (out,) = dashboard["volumes"]
    assert out["target"] == "/farm/out" and out["read_only"] is True
    moved = compose_config(
        tmp_path, FARM_DASHBOARD_BIND="10.1.2.3", FARM_DASHBOARD_HOST_PORT="9000"
    )["services"]["dashboard"]["ports"][0]
    assert (moved["host_ip"], moved["published"]) == ("10.1.2.3", "9000")


def test_compose_worker_is_a_scalable_gpu_service(compose: dict[str, Any]) -> None:
    worker = compose["services"]["worker"]
    assert worker["image"].startswith("blanketgen-farm/worker:")
    assert "container_name" not in worker, "a fixed name prevents --scale"
    assert not worker.get("ports"), "published ports prevent --scale"
    (device,) = worker["deploy"]["resources"]["reservations"]["devices"]
    assert device["driver"] == "nvidia" and "gpu" in device["capabilities"]
    env = worker["environment"]
    assert env["FARM_GPU"] == "auto" and env["FARM_DEVICE"] == "optix"
    locks = [v for v in worker["volumes"] if v["target"] == env["FARM_GPU_LOCK_DIR"]]
    assert [(v["type"], v["source"]) for v in locks] == [("volume", "gpu-locks")]
    assert worker["stop_signal"] == "SIGTERM"
    # `farm worker` allows its Celery process 60 s to hand the job back.
    assert worker["stop_grace_period"] == "1m30s"
    assert worker["depends_on"]["redis"]["condition"] == "service_healthy"


def test_compose_cpu_file_drops_only_the_gpu_reservation(tmp_path: Path) -> None:
    """A box without NVIDIA GPUs (README: FARM_DEVICE=cpu and compose.cpu.yaml in
    COMPOSE_FILE): Docker refuses to start a container that reserves a GPU where the
    NVIDIA runtime is missing, so no service may reserve one, and nothing else changes."""
    gpu = compose_config(tmp_path, FARM_DEVICE="cpu")["services"]
    result = run(
        [tool("docker-compose"), "--profile", "cli", "config", "--format", "json"],
        env=compose_env(tmp_path, FARM_DEVICE="cpu", COMPOSE_FILE="compose.yaml:compose.cpu.yaml"),
        cwd=DOCKER,
    )
    assert result.returncode == 0, result.stderr
    cpu = json.loads(result.stdout)["services"]
    for name, service in cpu.items():
        reservations = service.get("deploy", {}).get("resources", {}).get("reservations", {})
        assert not reservations.get("devices"), f"{name} still reserves a device"
    del gpu["worker"]["deploy"]["resources"]["reservations"]
    del cpu["worker"]["deploy"]["resources"]["reservations"]
    assert cpu == gpu
    assert "COMPOSE_FILE=compose.yaml:compose.cpu.yaml" in (DOCKER / "env.example").read_text()


def test_compose_gpu_worker_renders_and_can_take_every_stage(
    tmp_path: Path, compose: dict[str, Any]
) -> None:
    """The GPU service takes the render jobs only, unless a single-GPU box asks for all."""
    assert compose["services"]["worker"]["environment"]["FARM_WORKER_STAGES"] == "render"
    whole = compose_config(tmp_path, FARM_WORKER_STAGES="all")["services"]
    assert whole["worker"]["environment"]["FARM_WORKER_STAGES"] == "all"
    # The simulation workers' stage is theirs, not the GPU service's setting.
    assert whole["sim-worker"]["environment"]["FARM_WORKER_STAGES"] == "simulate"


#: What a simulation worker shares with the GPU worker, hardening included: a key set
#: on one (read_only, cap_drop, security_opt, user ...) must be set alike on the other.
SHARED_WORKER_KEYS = (
    "image",
    "command",
    "entrypoint",
    "secrets",
    "stop_signal",
    "stop_grace_period",
    "depends_on",
    "restart",
    "healthcheck",
    "read_only",
    "cap_drop",
    "cap_add",
    "security_opt",
    "user",
    "tmpfs",
    "privileged",
)


def test_compose_sim_worker_is_a_cpu_twin_of_the_gpu_worker(
    tmp_path: Path, compose: dict[str, Any]
) -> None:
    services = compose["services"]
    worker, sim = services["worker"], services["sim-worker"]
    # The worker image has bpy (Blender's cloth solver); the control image has none.
    assert sim["image"] == worker["image"]
    assert sim["image"].startswith("blanketgen-farm/worker:")
    assert sim["build"]["dockerfile"] == "docker/worker.Dockerfile"
    for key in SHARED_WORKER_KEYS:
        assert sim.get(key) == worker.get(key), f"sim-worker and worker differ in {key}"
    # No GPU: no device reservation, no GPU lock volume, and none from a default runtime.
    assert not sim.get("deploy", {}).get("resources", {}).get("reservations"), sim["deploy"]
    assert "gpus" not in sim and "runtime" not in sim
    assert all(v["target"] != "/var/lock/farm-gpu" for v in sim["volumes"])
    env = sim["environment"]
    assert env["FARM_WORKER_STAGES"] == "simulate"
    assert env["FARM_DEVICE"] == "cpu"
    assert env["NVIDIA_VISIBLE_DEVICES"] == "void"
    # Blender's threads follow the replica's CPU limit (FARM_SIM_CPUS, default 4).
    assert env["FARM_THREADS"] == "4"
    assert float(sim["deploy"]["resources"]["limits"]["cpus"]) == 4
    assert env["FARM_HEARTBEAT_FILE"] == worker["environment"]["FARM_HEARTBEAT_FILE"]
    assert "container_name" not in sim and not sim.get("ports"), "replicas need neither"
    # Two per box by default, as many as FARM_SIM_WORKERS says, none with 0.
    assert sim["deploy"]["replicas"] == 2
    for count in (5, 0):
        scaled = compose_config(tmp_path, FARM_SIM_WORKERS=str(count), FARM_SIM_THREADS="3")
        assert scaled["services"]["sim-worker"]["deploy"]["replicas"] == count
        assert scaled["services"]["sim-worker"]["environment"]["FARM_THREADS"] == "3"


def test_compose_farm_services_share_paths_and_settings(
    tmp_path: Path, compose: dict[str, Any]
) -> None:
    """A job spec names the paths `farm submit` saw: every service mounts the same ones."""
    services = compose["services"]
    mounts = {
        name: {v["target"]: v for v in services[name]["volumes"] if v["type"] == "bind"}
        for name in ("worker", "sim-worker", "cli")
    }
    for name, by_target in mounts.items():
        assert by_target["/data/3dpw"]["source"].endswith("/3dpw"), name
        assert by_target["/data/smpl"]["source"].endswith("/smpl"), name
        assert by_target["/data/3dpw"]["read_only"] is True, name
        assert by_target["/data/smpl"]["read_only"] is True, name
        assert not by_target["/farm/out"].get("read_only"), name
    assert mounts["worker"]["/farm/out"]["source"] == mounts["cli"]["/farm/out"]["source"]
    # The cloth tracks a simulation worker writes are read by the render workers.
    assert mounts["sim-worker"] == mounts["worker"]
    roles = {"worker": "worker", "sim-worker": "worker", "dashboard": "operator",
             "cli": "operator", "submit": "submit"}  # fmt: skip
    for name, role in roles.items():
        env = services[name]["environment"]
        assert env["FARM_REDIS_HOST"] == "redis", name
        assert env["FARM_REDIS_PASSWORD_FILE"] == f"/run/secrets/redis_{role}_password", name
        assert env["FARM_OUTPUT_ROOT"] == "/farm/out", name
        assert env["AWS_SHARED_CREDENTIALS_FILE"] == "/run/secrets/aws_credentials", name
    assert services["cli"]["profiles"] == ["cli"]
    assert set(compose["secrets"]) == {
        *(f"redis_{role}_password" for role in ("admin", "worker", "operator", "submit")),
        "dashboard_token",
        "aws_credentials",
    }
    s3 = compose_config(tmp_path, FARM_OUTPUT_ROOT="s3://renders/run1")["services"]
    for name in ("worker", "sim-worker"):
        assert s3[name]["environment"]["FARM_OUTPUT_ROOT"] == "s3://renders/run1", name
