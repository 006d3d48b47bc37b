# Who may open a connection to whom inside the cluster. Redis holds the ledger and the
# queue behind one password, and the dashboard's pages show the whole run to anyone
# who reaches its port: neither should be reachable from every pod of the cluster
# (another team's notebook, a compromised web app), only from the farm's own pods,
# chosen by their labels. Needs a network plugin that enforces NetworkPolicy (Calico,
# Cilium, the cloud providers' own); elsewhere these objects are accepted and ignored.
#
# Egress is closed too, but for what the farm's pods need: DNS, Redis (the pods that
# hold its password), and the object store (HTTPS) for an s3:// output root. A job
# that runs on scene data has no business opening any other connection (a token
# exfiltrated, a pod turned into a scanner). The shared volumes (NFS, CephFS, EFS) are
# mounted by the node, not the pod, and are not affected. The kubelet's probes and
# `kubectl port-forward` / `kubectl exec` do not pass through these rules (traffic from
# a pod's own node is always allowed).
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
---
# No egress from any pod of this namespace unless a rule below allows it (Redis itself,
# and the data loader, need none).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: farm-default-deny-egress
  labels:
    app.kubernetes.io/part-of: blanketgen-farm
spec:
  podSelector: {}
  policyTypes: ["Egress"]
---
# Name lookups (farm-redis, the object store's host) from the pods that connect out:
# the cluster DNS, on port 53 (kube-dns / CoreDNS pods are labelled k8s-app: kube-dns
# on most distributions; with NodeLocal DNSCache add its address, e.g.
#   - ipBlock: {cidr: 169.254.20.10/32}).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: farm-dns-egress
  labels:
    app.kubernetes.io/part-of: blanketgen-farm
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/part-of: blanketgen-farm
    matchExpressions:
      - key: app.kubernetes.io/name
        operator: In
        values: ["farm-worker", "farm-sim-workers", "farm-dashboard", "farm-submit"]
  policyTypes: ["Egress"]
  egress:
    - to:
        - namespaceSelector: {}
          podSelector:
            matchLabels:
              k8s-app: kube-dns
      ports:
        - protocol: UDP
          port: 53
        - protocol: TCP
          port: 53
---
# Redis, from the pods that hold its password (the other side of farm-redis-ingress).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: farm-redis-egress
  labels:
    app.kubernetes.io/part-of: blanketgen-farm
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/part-of: blanketgen-farm
    matchExpressions:
      - key: app.kubernetes.io/name
        operator: In
        values: ["farm-worker", "farm-sim-workers", "farm-dashboard", "farm-submit"]
  policyTypes: ["Egress"]
  egress:
    - to:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: farm-redis
      ports:
        - protocol: TCP
          port: 6379
---
# The object store of an s3:// output root (FARM_S3_ENDPOINT, or AWS S3 itself), over
# HTTPS. Its address is not known here: narrow the ipBlock to your store's range, and
# add its port if it is not 443 (MinIO's default is 9000). With the output root on the
# farm-output volume, this rule can be deleted.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: farm-object-store-egress
  labels:
    app.kubernetes.io/part-of: blanketgen-farm
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/part-of: blanketgen-farm
    matchExpressions:
      - key: app.kubernetes.io/name
        operator: In
        values: ["farm-worker", "farm-sim-workers", "farm-dashboard", "farm-submit"]
  policyTypes: ["Egress"]
  egress:
    - to:
        - ipBlock:
            cidr: 0.0.0.0/0
        - ipBlock:
            cidr: ::/0
      ports:
        - protocol: TCP
          port: 443
