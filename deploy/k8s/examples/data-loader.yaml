# The one pod that mounts farm-data read-write: fill the dataset volume once, then
# delete it. Every farm pod mounts farm-data read-only (see data/storage.yaml).
#   kubectl -n blanketgen-farm create -f deploy/k8s/examples/data-loader.yaml
#   kubectl -n blanketgen-farm wait --for=condition=Ready pod/farm-data-loader
#   kubectl -n blanketgen-farm cp ./3dpw farm-data-loader:/data/3dpw
#   kubectl -n blanketgen-farm cp ./smpl farm-data-loader:/data/smpl
#   kubectl -n blanketgen-farm delete pod farm-data-loader
# (`kubectl cp` needs tar in the container: busybox has it.) It runs as uid 1000, so
# the files belong to the farm's user. NFS-like volumes ignore fsGroup: where the
# volume's top folder is not writable by uid 1000, fill it on the file server instead.
# It needs no Redis, and the NetworkPolicies give it none. Not part of
# kustomization.yaml.
apiVersion: v1
kind: Pod
metadata:
  name: farm-data-loader
  labels:
    app.kubernetes.io/name: farm-data-loader
    app.kubernetes.io/part-of: blanketgen-farm
spec:
  restartPolicy: Never
  # Ends by itself after a day, should it be forgotten.
  activeDeadlineSeconds: 86400
  # No Kubernetes API token in the pod: nothing of the farm talks to the API
  # server, and a token a compromised job could read is a token it could use.
  automountServiceAccountToken: false
  securityContext:
    runAsNonRoot: true
    runAsUser: 1000
    runAsGroup: 1000
    fsGroup: 1000
    # The container runtime's default syscall filter; copying files needs nothing more.
    seccompProfile:
      type: RuntimeDefault
  containers:
    - name: loader
      # An exact release, not a moving tag.
      image: busybox:1.36.1
      command: ["sleep", "86400"]
      # No setuid gain (no_new_privs) and no capabilities: copying files needs none.
      securityContext:
        allowPrivilegeEscalation: false
        capabilities:
          drop: ["ALL"]
      volumeMounts:
        - name: data
          mountPath: /data
  volumes:
    - name: data
      persistentVolumeClaim:
        claimName: farm-data
