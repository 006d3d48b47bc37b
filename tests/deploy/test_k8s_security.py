"""Every pod of every manifest (examples too): the runtime-default seccomp profile, no
privilege escalation, and NetworkPolicies that let only the farm's own pods reach Redis
and the dashboard.
"""

from __future__ import annotations

from typing import Any

from farm_testing import selector_matches
from k8s_testing import k8s_documents, k8s_name, pod_labels, secrets_used, workloads


def test_workloads_are_all_found() -> None:
    names = {f"{w.doc['kind']}/{k8s_name(w.doc)}" for w in workloads()}
    assert {
        "Deployment/farm-worker",
        "Deployment/farm-sim-workers",
        "Deployment/farm-dashboard",
        "StatefulSet/farm-redis",
        "CronJob/farm-submit",
        "Pod/farm-data-loader",
    } <= names, names


def test_k8s_pods_use_the_runtime_default_seccomp_profile() -> None:
    for w in workloads():
        profile = w.pod.get("securityContext", {}).get("seccompProfile", {})
        assert profile.get("type") == "RuntimeDefault", (
            f"{w.where}: pod securityContext.seccompProfile.type must be RuntimeDefault"
        )
        assert w.pod["securityContext"].get("runAsNonRoot") is True, w.where


def test_k8s_containers_cannot_gain_privileges() -> None:
    for w in workloads():
        assert w.containers(), w.where
        for c in w.containers():
            ctx = c.get("securityContext", {})
            assert ctx.get("allowPrivilegeEscalation") is False, (
                f"{w.where} container {c['name']}: allowPrivilegeEscalation must be false"
            )
            assert ctx.get("capabilities", {}).get("drop") == ["ALL"], f"{w.where} {c['name']}"
            assert not ctx.get("privileged"), f"{w.where} {c['name']}"


def network_policies() -> list[dict[str, Any]]:
    return [doc for _, doc in k8s_documents() if doc["kind"] == "NetworkPolicy"]


def ingress_allowed(labels: dict[str, str], port: int, target: dict[str, str]) -> bool:
    """Whether a pod of this namespace with ``labels`` may connect to ``port`` of a pod
    with labels ``target``, under the manifests' NetworkPolicies."""
    selecting = [
        np
        for np in network_policies()
        if selector_matches(np["spec"]["podSelector"], target)
        and "Ingress" in np["spec"].get("policyTypes", ["Ingress"])
    ]
    if not selecting:
        return True  # not isolated
    for np in selecting:
        for rule in np["spec"].get("ingress", []):
            ports = rule.get("ports")
            if ports and not any(p.get("port") == port for p in ports):
                continue
            sources = rule.get("from")
            if not sources:
                return True
            for peer in sources:
                if set(peer) == {"podSelector"}:
                    if selector_matches(peer["podSelector"], labels):
                        return True
                else:
                    return True  # other namespaces or an address range: open beyond ours
    return False


def test_network_policies_isolate_every_farm_pod() -> None:
    deny = [
        np
        for np in network_policies()
        if np["spec"]["podSelector"] == {}
        and np["spec"].get("policyTypes") == ["Ingress"]
        and not np["spec"].get("ingress")
    ]
    assert deny, "no default-deny ingress NetworkPolicy for the namespace"
    for np in network_policies():
        for rule in np["spec"].get("ingress", []):
            assert rule.get("ports"), f"NetworkPolicy/{k8s_name(np)}: a rule for every port"
            for peer in rule.get("from", []):
                assert set(peer) == {"podSelector"}, (
                    f"NetworkPolicy/{k8s_name(np)}: only pods of this namespace, by label"
                )


def test_only_farm_pods_reach_redis_and_the_dashboard() -> None:
    redis_labels = pod_labels("StatefulSet", "farm-redis")
    dashboard_labels = pod_labels("Deployment", "farm-dashboard")
    # The pods that hold the Redis password are the ones that may connect to it.
    for w in workloads():
        if w.labels == redis_labels:
            continue
        holds_password = any(
            s.startswith("farm-redis-") for s in secrets_used({"volumes": w.pod.get("volumes", [])})
        )
        assert ingress_allowed(w.labels, 6379, redis_labels) == holds_password, w.where
        assert not ingress_allowed(w.labels, 6380, redis_labels), w.where
    assert ingress_allowed(pod_labels("Deployment", "farm-worker"), 8080, dashboard_labels)
    # Both kinds of worker reach the ledger (named, so that dropping the simulation
    # workers' label from the Redis policy fails here, not in production).
    for name in ("farm-worker", "farm-sim-workers"):
        assert ingress_allowed(pod_labels("Deployment", name), 6379, redis_labels), name
    foreign = [
        {},
        {"app.kubernetes.io/name": "notebook"},
        {"app.kubernetes.io/name": "farm-worker"},  # the name alone, not part of the farm
        {"app.kubernetes.io/part-of": "other", "app.kubernetes.io/name": "farm-worker"},
    ]
    for labels in foreign:
        assert not ingress_allowed(labels, 6379, redis_labels), labels
        assert not ingress_allowed(labels, 8080, dashboard_labels), labels
    # A worker has no port to reach at all.
    assert not ingress_allowed(dashboard_labels, 8080, pod_labels("Deployment", "farm-worker"))
