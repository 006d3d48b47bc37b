# GPU render workers: one `farm worker --stages render` per pod, one NVIDIA GPU per
# pod (the NVIDIA device plugin or GPU operator must run on the GPU nodes). They take
# the render jobs of split runs; the cloth simulations run on CPU pods beside them
# (deploy/k8s/sim-workers.yaml). Scale with
#   kubectl -n blanketgen-farm scale deployment/farm-worker --replicas=N
#
# Shutdown hands the current job back: Kubernetes runs the preStop hook, which
# sends SIGTERM to the worker (tini, PID 1, forwards it) and waits while the worker
# kills its Blender process, removes its staging output and releases its lease in
# the ledger, so another worker picks the job up at once instead of after the lease
# timeout. terminationGracePeriodSeconds bounds all of it (hook included); after it
# the kubelet sends SIGKILL and the lease expires as for a lost node.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: farm-worker
  labels:
    app.kubernetes.io/name: farm-worker
    app.kubernetes.io/part-of: blanketgen-farm
spec:
  replicas: 2
  # A rolling update must not stop all renders at once.
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 1
      maxSurge: 0
  selector:
    matchLabels:
      app.kubernetes.io/name: farm-worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: farm-worker
        app.kubernetes.io/part-of: blanketgen-farm
    spec:
      terminationGracePeriodSeconds: 120
      # No Kubernetes API token in the pod: nothing of the farm talks to the API
      # server, and a token a compromised job could read is a token it could use.
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000
        # The container runtime's default syscall filter: a worker runs Blender on
        # scene data, and nothing it does needs the syscalls the filter blocks.
        seccompProfile:
          type: RuntimeDefault
      # GPU node pools are commonly tainted so that only GPU pods land there.
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: worker
          # Pinned to the project's version (pyproject.toml), never `latest`: every
          # replica must run the same farm, and a rollout must be a visible change.
          image: blanketgen-farm/worker:0.1.0
          # The image's entry point (docker/farm-entrypoint.sh) runs
          # `farm worker --stages $FARM_WORKER_STAGES --device $FARM_DEVICE --gpu $FARM_GPU`,
          # with the Redis URL (built from the password file) in FARM_REDIS_URL, not on
          # the command line.
          args: ["worker"]
          # FARM_OUTPUT_ROOT, FARM_S3_ENDPOINT, FARM_DEVICE (deploy/k8s/settings.yaml).
          envFrom:
            - configMapRef:
                name: farm-settings
          env:
            - name: FARM_REDIS_HOST
              value: farm-redis
            # This role's Redis ACL user and its own password (docker/redis-acl.sh): the pod
            # holds no other role's password.
            - name: FARM_REDIS_USER
              value: farm-worker
            - name: FARM_REDIS_PASSWORD_FILE
              value: /run/secrets/farm-redis-worker/password
            # Render jobs (<queue>.render) and the combined jobs of unsplit runs
            # (<queue>); `all` takes the simulations too.
            - name: FARM_WORKER_STAGES
              value: render
            # The device plugin exposes exactly the allotted GPU, as index 0.
            - name: FARM_GPU
              value: "0"
            - name: FARM_HEARTBEAT_FILE
              value: /tmp/farm-heartbeat
            - name: AWS_SHARED_CREDENTIALS_FILE
              value: /run/secrets/farm-s3/credentials
          resources:
            requests:
              cpu: "4"
              memory: 16Gi
            limits:
              memory: 32Gi
              nvidia.com/gpu: 1
          # Up to 10 minutes to start (Redis reachable, first heartbeat written).
          startupProbe:
            exec:
              command: ["/usr/local/bin/farm-healthcheck.sh", "120"]
            periodSeconds: 15
            failureThreshold: 40
          # Liveness: the worker's loop is alive (its health file is younger than 2
          # minutes). A Redis outage does not fail it: the worker rides it out and a
          # render in progress goes on, so Redis restarting never restarts the workers.
          livenessProbe:
            exec:
              command: ["/usr/local/bin/farm-healthcheck.sh", "120"]
            periodSeconds: 30
            timeoutSeconds: 5
            failureThreshold: 3
          # Readiness: alive AND its ledger heartbeat went through. While Redis is
          # unreachable the health file says `degraded` and the pod shows not ready
          # (kubectl get pods, rollouts wait for it) without being restarted.
          readinessProbe:
            exec:
              command: ["/usr/local/bin/farm-healthcheck.sh", "--ready", "120"]
            periodSeconds: 15
            timeoutSeconds: 5
            failureThreshold: 2
          lifecycle:
            preStop:
              exec:
                command:
                  - /bin/sh
                  - -c
                  - kill -TERM 1; while kill -0 1 2>/dev/null; do sleep 1; done
          # No setuid gain (no_new_privs) and no capabilities: the worker needs none.
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            # The dataset is read-only for the farm (see data/storage.yaml).
            - name: data
              mountPath: /data/3dpw
              subPath: 3dpw
              readOnly: true
            - name: data
              mountPath: /data/smpl
              subPath: smpl
              readOnly: true
            - name: output
              mountPath: /farm/out
            - name: scratch
              mountPath: /tmp
            - name: redis-password
              mountPath: /run/secrets/farm-redis-worker
              readOnly: true
            - name: s3-credentials
              mountPath: /run/secrets/farm-s3
              readOnly: true
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: farm-data
            readOnly: true
        - name: output
          persistentVolumeClaim:
            claimName: farm-output
        # Blender's per-job work directory and the staging of a video before upload.
        - name: scratch
          emptyDir:
            sizeLimit: 50Gi
        - name: redis-password
          secret:
            secretName: farm-redis-worker
        - name: s3-credentials
          secret:
            secretName: farm-s3
            optional: true
