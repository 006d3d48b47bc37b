"""Every image a deployment runs is pinned: the project's own at its version, Redis at
an exact release, nothing ``latest``; compose and Kubernetes run the same Redis.
"""

from __future__ import annotations

import re
from typing import Any

from deploy_testing import DOCKER, K8S, OUR_IMAGES, ROOT, SLURM, readme_deployment_section
from k8s_testing import pod_spec, workloads


def project_version() -> str:
    import tomllib

    return str(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"])


EXACT_REDIS = re.compile(r"redis:\d+\.\d+\.\d+(-[a-z0-9]+)?")


def image_problem(image: str) -> str | None:
    """Why ``image`` is not pinned (None when it is)."""
    if "@sha256:" in image:
        return None
    name, _, tag = image.rpartition(":")
    if not name or "/" in tag:
        return "has no tag (that is `latest`)"
    if tag == "latest":
        return "is `latest`"
    if name in OUR_IMAGES and tag != project_version():
        return f"is not the project's version {project_version()} (pyproject.toml)"
    if name == "redis" and not EXACT_REDIS.fullmatch(image):
        return "is not an exact Redis release (redis:X.Y.Z)"
    if not re.search(r"\d", tag):
        return "names no version"
    return None


def test_image_pin_check_really_checks() -> None:
    version = project_version()
    for bad in (
        "blanketgen-farm/worker",
        "blanketgen-farm/worker:latest",
        "blanketgen-farm/control:0.0.0-old",
        "redis:7.4-bookworm",
        "redis",
        "busybox:stable",
        "registry.example.org:5000/busybox",
    ):
        assert image_problem(bad), bad
    for good in (
        f"blanketgen-farm/worker:{version}",
        "redis:7.4.2-bookworm",
        "redis:7.2.5",
        "busybox:1.36.1",
        "busybox@sha256:" + "0" * 64,
    ):
        assert image_problem(good) is None, good


def test_k8s_images_are_pinned() -> None:
    problems = [
        f"{w.where} container {c['name']}: image {c['image']} {why}"
        for w in workloads()
        for c in w.containers()
        if (why := image_problem(c["image"]))
    ]
    assert not problems, "\n".join(problems)
    images = {c["image"] for w in workloads() for c in w.containers()}
    assert f"blanketgen-farm/worker:{project_version()}" in images
    assert f"blanketgen-farm/control:{project_version()}" in images


def test_compose_images_are_pinned(compose: dict[str, Any]) -> None:
    for name, service in compose["services"].items():
        assert image_problem(service["image"]) is None, f"compose {name}: {service['image']}"
    (k8s_redis,) = [c["image"] for c in pod_spec("StatefulSet", "farm-redis")["containers"]]
    assert compose["services"]["redis"]["image"] == k8s_redis, "compose and k8s run other Redis"


def test_no_deployment_file_names_latest() -> None:
    section, _ = readme_deployment_section()
    texts = {"README.md (Deployment)": section}
    for path in [*DOCKER.iterdir(), *K8S.rglob("*"), *SLURM.iterdir()]:
        if path.is_file():
            texts[str(path.relative_to(ROOT))] = path.read_text()
    for where, text in texts.items():
        assert not re.search(r"[\w/.-]:latest\b", text), f"{where} names a :latest image"
