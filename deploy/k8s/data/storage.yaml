# Shared volumes. Every pod mounts them at the same paths (/data/3dpw, /data/smpl,
# /farm/out) because a job spec names the paths `farm submit` saw.
#
# Both claims need a storage class that serves many nodes at once (NFS, CephFS,
# Amazon EFS, Google Filestore, Azure Files ...): set storageClassName to yours, or
# bind them to PersistentVolumes you created for an existing export (below). Most
# clusters' default class is ReadWriteOnce only and will leave these claims Pending.
#
# Keep the data when a claim goes: give the claims a storage class whose
# reclaimPolicy is Retain (most default classes say Delete, which deletes the volume
# and its files with the claim), e.g.
#   apiVersion: storage.k8s.io/v1
#   kind: StorageClass
#   metadata: {name: farm-rwx-retain}
#   provisioner: <your RWX provisioner, e.g. efs.csi.aws.com, nfs.csi.k8s.io>
#   reclaimPolicy: Retain
# or set `persistentVolumeReclaimPolicy: Retain` on the bound volumes
# (`kubectl patch pv <name> -p '{"spec":{"persistentVolumeReclaimPolicy":"Retain"}}'`).
# These claims are in deploy/k8s/data/, not in deploy/k8s/kustomization.yaml, so that
# `kubectl delete -k deploy/k8s` (tearing the farm down) leaves them alone.
#
# farm-data holds the dataset and the SMPL models:
#   <volume>/3dpw/{sequenceFiles,imageFiles}   <volume>/smpl/SMPL_*.pkl
# It is ReadWriteMany, not ReadOnlyMany, on purpose: a dynamically provisioned volume
# starts empty, and a ReadOnlyMany one could never be filled. The farm still only
# reads it: every farm pod mounts it with `readOnly: true` (the claim in the pod's
# volumes and each volumeMount). Fill it once with deploy/k8s/examples/data-loader.yaml
# (the one pod that mounts it read-write), or on the file server itself.
#
# For a dataset that already sits on an NFS export, bind the claim to a static volume
# instead (then ReadOnlyMany is right, as the data is already there): create
#   apiVersion: v1
#   kind: PersistentVolume
#   metadata: {name: farm-data-nfs}
#   spec:
#     capacity: {storage: 100Gi}
#     accessModes: ["ReadOnlyMany"]
#     persistentVolumeReclaimPolicy: Retain
#     nfs: {server: nfs.example.org, path: /export/blanketgen-data, readOnly: true}
# and give this claim `storageClassName: ""`, `volumeName: farm-data-nfs` and
# `accessModes: ["ReadOnlyMany"]`.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: farm-data
  labels:
    app.kubernetes.io/part-of: blanketgen-farm
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 100Gi
---
# The output root: rendered videos under <split>/<sequence>/<video>/ with their
# manifests. Not needed when the output root is an object store (s3://...): then
# drop this claim and the /farm/out mounts (or leave it, unused).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: farm-output
  labels:
    app.kubernetes.io/part-of: blanketgen-farm
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 500Gi
