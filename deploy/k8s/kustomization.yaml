# kubectl apply -k deploy/k8s/data   # once: the namespace and the data's claims
# kubectl apply -k deploy/k8s        # the farm
#
# The namespace and the claims that hold the dataset and the output (data/) are not in
# this kustomization, on purpose: `kubectl delete -k deploy/k8s` deletes what is listed
# here, and with the Namespace listed it deleted the namespace and with it every claim in
# it (the outputs, the dataset, the ledger), whose volumes a default storage class then
# deletes too. So tearing the farm down with `kubectl delete -k deploy/k8s` keeps the
# data; deleting it is a separate, explicit step (see the README).
# The manifests pin the farm images to the project's version (pyproject.toml) and
# Redis to an exact release; never `latest`, so that every pod runs the same code and
# an upgrade is a change in this folder. Point the images at your registry first, for
# example:
#   cd deploy/k8s && kustomize edit set image \
#     blanketgen-farm/worker=registry.example.org/blanketgen-farm/worker:0.1.0 \
#     blanketgen-farm/control=registry.example.org/blanketgen-farm/control:0.1.0
# The Secrets farm-redis, farm-dashboard (and, for s3:// output, farm-s3) are created
# by the operator (see the README's deployment section); none is stored here.
# The number of GPU render workers and of CPU simulation workers (two per GPU worker
# by default) can be kept here too:
#   cd deploy/k8s && kustomize edit set replicas farm-worker=8 farm-sim-workers=16
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: blanketgen-farm
resources:
  - settings.yaml
  - redis.yaml
  - dashboard.yaml
  - workers.yaml
  - sim-workers.yaml
  # The submit Job's template (a suspended CronJob), so that its image is rewritten too.
  - submit.yaml
  - networkpolicy.yaml
