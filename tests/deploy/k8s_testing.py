"""The Kubernetes manifests of deploy/k8s as the deploy tests read them: each document,
an object by kind and name, and the pods every workload starts, with their volumes,
Secrets, environment and labels.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from deploy_testing import K8S, ROOT


def k8s_manifests() -> list[Path]:
    """The manifests (examples/ too), not the kustomization."""
    return sorted(p for p in K8S.rglob("*.yaml") if p.name != "kustomization.yaml")


def k8s_documents() -> Iterator[tuple[Path, dict[str, Any]]]:
    for path in k8s_manifests():
        for doc in yaml.safe_load_all(path.read_text()):
            if doc:
                yield path, doc


def k8s_name(doc: dict[str, Any]) -> str:
    """The object's name, or its generateName (``farm-submit-``) for a one-off Job."""
    meta = doc.get("metadata", {})
    return str(meta.get("name") or meta.get("generateName") or "?")


def k8s_object(kind: str, name: str) -> dict[str, Any]:
    for _, doc in k8s_documents():
        if doc["kind"] == kind and k8s_name(doc) == name:
            return doc
    raise AssertionError(f"no {kind}/{name} in deploy/k8s")


def pod_spec(kind: str, name: str) -> dict[str, Any]:
    return k8s_object(kind, name)["spec"]["template"]["spec"]


def volume_claims(spec: dict[str, Any]) -> dict[str, str]:
    return {
        v["name"]: v["persistentVolumeClaim"]["claimName"]
        for v in spec["volumes"]
        if "persistentVolumeClaim" in v
    }


def secrets_used(spec: dict[str, Any]) -> set[str]:
    """The Secrets a pod mounts, as a volume of its own or in a projected volume."""
    names = {v["secret"]["secretName"] for v in spec["volumes"] if "secret" in v}
    for v in spec["volumes"]:
        names |= {
            src["secret"]["name"] for src in v.get("projected", {}).get("sources", [])
            if "secret" in src
        }  # fmt: skip
    return names


def container_env(container: dict[str, Any]) -> dict[str, Any]:
    return {e["name"]: e for e in container.get("env", [])}


#: Workload kinds and where their pod spec sits.
POD_TEMPLATE_PATHS: dict[str, tuple[str, ...]] = {
    "Pod": ("spec",),
    "Deployment": ("spec", "template", "spec"),
    "StatefulSet": ("spec", "template", "spec"),
    "DaemonSet": ("spec", "template", "spec"),
    "ReplicaSet": ("spec", "template", "spec"),
    "Job": ("spec", "template", "spec"),
    "CronJob": ("spec", "jobTemplate", "spec", "template", "spec"),
}


@dataclass(frozen=True)
class Workload:
    where: str
    doc: dict[str, Any]
    pod: dict[str, Any]
    labels: dict[str, str]

    def containers(self) -> list[dict[str, Any]]:
        """Init containers too: they run with the pod's volumes and privileges."""
        return [
            *self.pod.get("initContainers", []),
            *self.pod.get("containers", []),
            *self.pod.get("ephemeralContainers", []),
        ]


def workloads() -> list[Workload]:
    """Every pod the manifests can start, with the labels its pods carry."""
    found = []
    for path, doc in k8s_documents():
        route = POD_TEMPLATE_PATHS.get(doc["kind"])
        if route is None:
            continue
        node: Any = doc
        for key in route:
            node = node[key]
        if doc["kind"] == "Pod":
            labels = doc["metadata"].get("labels", {})
        else:
            meta_route = route[:-1] + ("metadata",)
            meta: Any = doc
            for key in meta_route:
                meta = meta.get(key, {})
            labels = meta.get("labels", {})
        where = f"{path.relative_to(ROOT)} {doc['kind']}/{k8s_name(doc)}"
        found.append(Workload(where, doc, node, dict(labels)))
    return found


def pod_labels(kind: str, name: str) -> dict[str, str]:
    (w,) = [w for w in workloads() if w.doc["kind"] == kind and k8s_name(w.doc) == name]
    return w.labels
