# The farm's data: its namespace and the claims of the dataset and the output root.
#   kubectl apply -k deploy/k8s/data     # once, before `kubectl apply -k deploy/k8s`
# Kept out of deploy/k8s/kustomization.yaml so that tearing the farm down
# (`kubectl delete -k deploy/k8s`) never deletes the namespace or the claims, and with
# them the volumes. Never run `kubectl delete -k deploy/k8s/data` (or `kubectl delete
# namespace blanketgen-farm`) unless the outputs, the dataset and the ledger are to go.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: blanketgen-farm
resources:
  - namespace.yaml
  - storage.yaml
