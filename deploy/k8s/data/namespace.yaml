# Everything of the farm lives in one namespace (both kustomizations set it on all).
# Applied with the data's claims (deploy/k8s/data/kustomization.yaml), not with the farm:
# deleting the namespace deletes every claim in it.
#
# Pod Security Admission: every farm pod already meets the `restricted` profile
# (non-root, no privilege escalation, all capabilities dropped, RuntimeDefault seccomp,
# no host paths), so the namespace enforces it: a pod added later that does not is
# refused instead of quietly running with more than it needs.
apiVersion: v1
kind: Namespace
metadata:
  name: blanketgen-farm
  labels:
    app.kubernetes.io/part-of: blanketgen-farm
    pod-security.kubernetes.io/enforce: restricted
    pod-security.kubernetes.io/enforce-version: latest
    pod-security.kubernetes.io/audit: restricted
    pod-security.kubernetes.io/warn: restricted
