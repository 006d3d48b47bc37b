"""The Kubernetes manifests against the Kubernetes OpenAPI schemas (kubernetes-validate,
strict), and what each object must be: the kustomization, Redis, the GPU and
simulation workers, the dashboard, the claims, the shared settings and the submit Job.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml
from deploy_testing import K8S, OUR_IMAGES, readme_deployment_section
from farm_testing import selector_matches
from k8s_testing import (
    Workload,
    container_env,
    k8s_documents,
    k8s_manifests,
    k8s_name,
    k8s_object,
    pod_labels,
    pod_spec,
    secrets_used,
    volume_claims,
    workloads,
)


def kubernetes_version() -> str:
    import kubernetes_validate

    return kubernetes_validate.latest_version()


@pytest.mark.parametrize("manifest", k8s_manifests(), ids=lambda p: str(p.relative_to(K8S)))
def test_k8s_manifest_validates_against_the_kubernetes_schemas(manifest: Path) -> None:
    import kubernetes_validate

    docs = [d for d in yaml.safe_load_all(manifest.read_text()) if d]
    assert docs, f"{manifest.name} is empty"
    for doc in docs:
        try:
            kubernetes_validate.validate(doc, kubernetes_version(), strict=True)
        except kubernetes_validate.ValidationError as e:
            raise AssertionError(
                f"{manifest.name}: {doc['kind']}/{k8s_name(doc)}: {e.message} at"
                f" {'.'.join(str(p) for p in e.path)}"
            ) from None


def test_k8s_validation_really_checks() -> None:
    import copy

    import kubernetes_validate

    broken = copy.deepcopy(k8s_object("Deployment", "farm-worker"))
    broken["spec"]["template"]["spec"]["containers"][0]["livenessprobe"] = {}
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(broken, kubernetes_version(), strict=True)


def test_kustomization_lists_every_manifest() -> None:
    kustomization = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    assert kustomization["kind"] == "Kustomization"
    assert (
        kustomization["namespace"] == k8s_object("Namespace", "blanketgen-farm")["metadata"]["name"]
    )
    listed = set(kustomization["resources"])
    # examples/ are one-off pods, created by hand; data/ is a kustomization of its own.
    present = {p.name for p in K8S.glob("*.yaml") if p.name != "kustomization.yaml"}
    assert listed == present
    data = yaml.safe_load((K8S / "data" / "kustomization.yaml").read_text())
    assert set(data["resources"]) == {
        p.name for p in (K8S / "data").glob("*.yaml") if p.name != "kustomization.yaml"
    }


def test_k8s_redis_is_a_statefulset_with_a_volume_and_a_secret() -> None:
    sts = k8s_object("StatefulSet", "farm-redis")
    spec = sts["spec"]["template"]["spec"]
    (claim,) = sts["spec"]["volumeClaimTemplates"]
    (container,) = spec["containers"]
    assert [
        m["mountPath"] for m in container["volumeMounts"] if m["name"] == claim["metadata"]["name"]
    ] == ["/data"]
    assert {f"farm-redis-{r}" for r in ("admin", "worker", "operator", "submit")} <= (
        secrets_used(spec)
    )
    script = " ".join(container["command"])
    assert "redis-acl.sh" in script and "include /usr/local/etc/redis/redis.conf" in script
    assert (
        sts["spec"]["serviceName"]
        == k8s_object("Service", "farm-redis-headless")["metadata"]["name"]
    )


def test_k8s_workers_request_one_gpu_and_hand_jobs_back() -> None:
    spec = pod_spec("Deployment", "farm-worker")
    (container,) = spec["containers"]
    assert container["resources"]["limits"]["nvidia.com/gpu"] == 1
    env = {e["name"]: e for e in container["env"]}
    assert env["FARM_GPU"]["value"] == "0"
    assert env["FARM_HEARTBEAT_FILE"]["value"].startswith("/tmp/")
    for probe in ("livenessProbe", "startupProbe"):
        assert container[probe]["exec"]["command"][0] == "/usr/local/bin/farm-healthcheck.sh"
    pre_stop = " ".join(container["lifecycle"]["preStop"]["exec"]["command"])
    assert "kill -TERM 1" in pre_stop
    assert spec["terminationGracePeriodSeconds"] >= 60
    assert spec["securityContext"]["runAsNonRoot"] is True
    claims = volume_claims(spec)
    mounts = {m["mountPath"]: m for m in container["volumeMounts"]}
    assert claims[mounts["/data/3dpw"]["name"]] == "farm-data" and mounts["/data/3dpw"]["readOnly"]
    assert claims[mounts["/data/smpl"]["name"]] == "farm-data" and mounts["/data/smpl"]["readOnly"]
    assert claims[mounts["/farm/out"]["name"]] == "farm-output"
    # Dynamically provisioned, so it starts empty: it must be writable to be filled
    # (the farm's pods mount it read-only; see the storage tests).
    assert k8s_object("PersistentVolumeClaim", "farm-data")["spec"]["accessModes"] == [
        "ReadWriteMany"
    ]
    assert k8s_object("PersistentVolumeClaim", "farm-output")["spec"]["accessModes"] == [
        "ReadWriteMany"
    ]
    assert "farm-redis-worker" in secrets_used(spec)


def test_k8s_gpu_workers_take_the_render_stage() -> None:
    (container,) = pod_spec("Deployment", "farm-worker")["containers"]
    assert container_env(container)["FARM_WORKER_STAGES"]["value"] == "render"


def test_k8s_sim_workers_run_on_cpus_beside_the_gpu_workers() -> None:
    deployment = k8s_object("Deployment", "farm-sim-workers")
    spec = pod_spec("Deployment", "farm-sim-workers")
    gpu_spec = pod_spec("Deployment", "farm-worker")
    (container,) = spec["containers"]
    (gpu_container,) = gpu_spec["containers"]
    assert deployment["spec"]["replicas"] >= 1
    # Selectors apart: neither Deployment may adopt the other's pods.
    sim_selector = deployment["spec"]["selector"]
    gpu_selector = k8s_object("Deployment", "farm-worker")["spec"]["selector"]
    assert not selector_matches(sim_selector, pod_labels("Deployment", "farm-worker"))
    assert not selector_matches(gpu_selector, pod_labels("Deployment", "farm-sim-workers"))
    # The worker image (bpy), through the entry point's worker mode, simulate stage.
    assert container["image"] == gpu_container["image"]
    assert container["args"] == ["worker"] and "command" not in container
    env = container_env(container)
    assert env["FARM_WORKER_STAGES"]["value"] == "simulate"
    assert env["NVIDIA_VISIBLE_DEVICES"]["value"] == "void"
    assert "FARM_GPU" not in env
    # CPU only: CPU requests and limits, no GPU anywhere, no GPU-node toleration.
    resources = container["resources"]
    for section in ("requests", "limits"):
        assert not [k for k in resources[section] if "gpu" in k], resources
        assert resources[section]["cpu"], section
    assert not [t for t in spec.get("tolerations", []) if "gpu" in t.get("key", "")]
    # Blender's threads follow the CPU limit of this very container.
    threads = env["FARM_THREADS"]["valueFrom"]["resourceFieldRef"]
    assert threads["resource"] == "limits.cpu" and threads["containerName"] == container["name"]
    # The same settings, secrets, volumes, probes, shutdown and hardening as the GPU
    # workers; only the scratch volume's size differs.
    assert container["envFrom"] == gpu_container["envFrom"]
    gpu_env = container_env(gpu_container)
    for name in (
        "FARM_REDIS_HOST",
        "FARM_REDIS_PASSWORD_FILE",
        "FARM_HEARTBEAT_FILE",
        "AWS_SHARED_CREDENTIALS_FILE",
    ):
        assert env[name] == gpu_env[name], name
    for key in ("volumeMounts", "securityContext", "lifecycle", "livenessProbe", "startupProbe"):
        assert container[key] == gpu_container[key], key
    for key in ("securityContext", "terminationGracePeriodSeconds"):
        assert spec[key] == gpu_spec[key], key
    assert volume_claims(spec) == volume_claims(gpu_spec)
    assert secrets_used(spec) == secrets_used(gpu_spec)
    # The output root's volume is shared: the render workers read the tracks there.
    mounts = {m["mountPath"]: m for m in container["volumeMounts"]}
    assert volume_claims(spec)[mounts["/farm/out"]["name"]] == "farm-output"
    assert not mounts["/farm/out"].get("readOnly")


def test_k8s_dashboard_has_a_service_and_a_token() -> None:
    spec = pod_spec("Deployment", "farm-dashboard")
    (container,) = spec["containers"]
    service = k8s_object("Service", "farm-dashboard")
    assert service["spec"]["type"] == "ClusterIP"
    assert (
        service["spec"]["selector"]
        == k8s_object("Deployment", "farm-dashboard")["spec"]["selector"]["matchLabels"]
    )
    (port,) = container["ports"]
    assert (
        port["containerPort"] == 8080 and service["spec"]["ports"][0]["targetPort"] == port["name"]
    )
    assert {"farm-redis-operator", "farm-dashboard"} <= secrets_used(spec)
    env = {e["name"]: e.get("value") for e in container["env"]}
    assert env["FARM_DASHBOARD_TOKEN_FILE"] == "/run/secrets/farm-dashboard/token"


def test_k8s_claims_can_be_filled() -> None:
    """A ReadOnlyMany claim that is provisioned on demand is an empty volume nobody can
    write into; only a claim bound to an existing volume (volumeName) may be ReadOnlyMany."""
    for path, doc in k8s_documents():
        if doc["kind"] != "PersistentVolumeClaim":
            continue
        spec = doc["spec"]
        if "ReadOnlyMany" in spec.get("accessModes", []):
            assert spec.get("volumeName") or spec.get("dataSource"), (
                f"{path.name}: PersistentVolumeClaim/{k8s_name(doc)} is ReadOnlyMany and"
                " dynamically provisioned: it would be empty and could never be filled"
            )


def test_k8s_farm_pods_mount_the_dataset_read_only() -> None:
    """farm-data is writable (to be filled); only the loader pod may write it."""
    writers, readers = [], []
    for w in workloads():
        data_volumes = {
            v["name"]: v["persistentVolumeClaim"]
            for v in w.pod.get("volumes", [])
            if v.get("persistentVolumeClaim", {}).get("claimName") == "farm-data"
        }
        if not data_volumes:
            continue
        mounts = [
            m
            for c in w.containers()
            for m in c.get("volumeMounts", [])
            if m["name"] in data_volumes
        ]
        read_only = all(v.get("readOnly") is True for v in data_volumes.values()) and all(
            m.get("readOnly") is True for m in mounts
        )
        (readers if read_only else writers).append(k8s_name(w.doc))
    assert writers == ["farm-data-loader"], f"pods that may write the dataset: {writers}"
    assert {"farm-worker", "farm-sim-workers", "farm-submit"} <= set(readers), readers


def farm_workloads() -> list[Workload]:
    return [
        w for w in workloads() if any(c["image"].startswith(OUR_IMAGES) for c in w.containers())
    ]


def test_k8s_settings_reach_every_farm_pod_whole() -> None:
    settings = k8s_object("ConfigMap", "farm-settings")["data"]
    assert {"FARM_OUTPUT_ROOT", "FARM_S3_ENDPOINT", "FARM_DEVICE"} <= set(settings)
    for key in settings:
        assert re.fullmatch(r"(FARM|AWS)_[A-Z0-9_]+", key), (
            f"farm-settings key {key} is no variable"
        )
    assert {k8s_name(w.doc) for w in farm_workloads()} == {
        "farm-worker",
        "farm-sim-workers",
        "farm-dashboard",
        "farm-submit",
    }
    for w in farm_workloads():
        for c in w.pod["containers"]:
            refs = [e["configMapRef"]["name"] for e in c.get("envFrom", []) if "configMapRef" in e]
            assert refs == ["farm-settings"], f"{w.where}: envFrom farm-settings, got {refs}"
            shadowed = {e["name"] for e in c.get("env", [])} & set(settings)
            assert not shadowed, f"{w.where}: env overrides farm-settings' {sorted(shadowed)}"


def test_k8s_submit_job_plans_like_the_workers() -> None:
    cron = k8s_object("CronJob", "farm-submit")
    # A template only: never started on its schedule, one Job per `create job --from`.
    assert cron["spec"]["suspend"] is True
    job = cron["spec"]["jobTemplate"]
    assert job["spec"]["ttlSecondsAfterFinished"] > 0 and job["spec"]["backoffLimit"] == 0
    (submit,) = job["spec"]["template"]["spec"]["containers"]
    (worker,) = pod_spec("Deployment", "farm-worker")["containers"]
    assert submit["args"][0] == "submit"
    # The output root comes from farm-settings (FARM_OUTPUT_ROOT), as the workers' does.
    assert "--out" not in submit["args"] and not any(a.startswith("--out=") for a in submit["args"])
    assert submit["envFrom"] == worker["envFrom"]
    job_env = {e["name"]: e.get("value") for e in submit["env"]}
    worker_env = {e["name"]: e.get("value") for e in worker["env"]}
    for name in ("FARM_REDIS_HOST", "AWS_SHARED_CREDENTIALS_FILE"):
        assert job_env.get(name) == worker_env[name], name
    # Its own Redis user and password, not the workers'.
    assert job_env["FARM_REDIS_USER"] == "farm-submit"
    assert job_env["FARM_REDIS_PASSWORD_FILE"] == "/run/secrets/farm-redis-submit/password"
    job_spec = job["spec"]["template"]["spec"]
    assert {"farm-redis-submit", "farm-s3"} <= secrets_used(job_spec)
    mounts = {m["mountPath"] for m in submit["volumeMounts"]}
    assert {
        m["mountPath"]
        for m in worker["volumeMounts"]
        if m["mountPath"] not in ("/tmp", "/run/secrets/farm-redis-worker")
    } <= mounts


def test_submit_job_is_documented_with_create_job_from_the_template() -> None:
    """Each submit is a Job of its own, made from the template with `kubectl create job
    --from`: the old one-off Job file (outside the kustomization) is gone from the docs."""
    section, _ = readme_deployment_section()
    texts = {"README.md": section, "deploy/k8s/submit.yaml": (K8S / "submit.yaml").read_text()}
    for where, text in texts.items():
        assert re.search(r"kubectl .*create job \S+ --from=cronjob/farm-submit", text), where
        assert "examples/submit-job.yaml" not in text, where
