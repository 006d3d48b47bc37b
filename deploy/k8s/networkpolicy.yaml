# Who may open a connection to whom inside the cluster. Redis holds the ledger and the
# queue behind one password, and the dashboard's pages show the whole run to anyone
# who reaches its port: neither should be reachable from every pod of the cluster
# (another team's notebook, a compromised web app), only from the farm's own pods,
# chosen by their labels. Needs a network plugin that enforces NetworkPolicy (Calico,
# Cilium, the cloud providers' own); elsewhere these objects are accepted and ignored.
#
# Egress stays open: workers write to an object store and everything resolves names.
# The kubelet's probes and `kubectl port-forward` / `kubectl exec` do not pass through
# these rules (traffic from a pod's own node is always allowed).
#
# First, no ingress to any pod of this namespace unless a rule below allows it.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: farm-default-deny-ingress
  labels:
    app.kubernetes.io/part-of: blanketgen-farm
spec:
  podSelector: {}
  policyTypes: ["Ingress"]
---
# Redis, on its port only, from the pods that hold its password: the render and the
# simulation workers (farm-worker, farm-sim-workers), the dashboard and the submit Job
# (deploy/k8s/submit.yaml). A pod of another namespace never matches (a
# podSelector alone selects in this namespace only).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: farm-redis-ingress
  labels:
    app.kubernetes.io/name: farm-redis
    app.kubernetes.io/part-of: blanketgen-farm
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: farm-redis
  policyTypes: ["Ingress"]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/part-of: blanketgen-farm
            matchExpressions:
              - key: app.kubernetes.io/name
                operator: In
                values: ["farm-worker", "farm-sim-workers", "farm-dashboard", "farm-submit"]
      ports:
        - protocol: TCP
          port: 6379
---
# The dashboard, on its port only, from the farm's own pods. Operators reach it with
# `kubectl port-forward`, which these rules do not block. For an Ingress controller in
# front of it, add its namespace here, e.g. a second `from` entry:
#   - namespaceSelector:
#       matchLabels:
#         kubernetes.io/metadata.name: ingress-nginx
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: farm-dashboard-ingress
  labels:
    app.kubernetes.io/name: farm-dashboard
    app.kubernetes.io/part-of: blanketgen-farm
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: farm-dashboard
  policyTypes: ["Ingress"]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/part-of: blanketgen-farm
      ports:
        - protocol: TCP
          port: 8080
