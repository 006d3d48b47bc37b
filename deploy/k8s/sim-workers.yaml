# CPU simulation workers: `farm worker --stages simulate --device cpu`, Blender's cloth
# solver for the simulate jobs of split runs (<queue>.simulate). Each writes its cloth
# track into the output root's .farm/tracks/ on the farm-output volume, where a GPU
# render worker (deploy/k8s/workers.yaml) picks it up; the simulation is the CPU-bound
# part, so there are more of these than GPU workers (two per GPU worker by default).
# No GPU: no nvidia.com/gpu limit, no GPU toleration (they land on CPU nodes; add the
# workers' nvidia.com/gpu toleration to let them use the GPU nodes' spare cores too).
# Scale with
#   kubectl -n blanketgen-farm scale deployment/farm-sim-workers --replicas=N
# or keep the number in kustomization.yaml (`kustomize edit set replicas`).
#
# Shutdown hands the current job back as for the render workers: the preStop hook
# sends SIGTERM and waits, within terminationGracePeriodSeconds.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: farm-sim-workers
  labels:
    app.kubernetes.io/name: farm-sim-workers
    app.kubernetes.io/part-of: blanketgen-farm
spec:
  replicas: 4
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 1
      maxSurge: 0
  selector:
    matchLabels:
      app.kubernetes.io/name: farm-sim-workers
  template:
    metadata:
      labels:
        # Admitted to Redis by NetworkPolicy/farm-redis-ingress (networkpolicy.yaml).
        app.kubernetes.io/name: farm-sim-workers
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
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: worker
          # The worker image (the control image has no bpy), pinned like the workers'.
          image: blanketgen-farm/worker:0.1.0
          # The entry point (docker/farm-entrypoint.sh) runs
          # `farm worker --stages simulate --device cpu`: no --gpu, no GPU claimed,
          # FARM_DEVICE from farm-settings does not apply to a simulation worker.
          args: ["worker"]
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
            - name: FARM_WORKER_STAGES
              value: simulate
            # Blender's CPU threads: the container's CPU limit, not the node's cores
            # (which Blender would otherwise count, and then be throttled).
            - name: FARM_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: worker
                  resource: limits.cpu
                  divisor: "1"
            # Where the NVIDIA runtime is the nodes' default, an image's
            # NVIDIA_VISIBLE_DEVICES=all would hand a pod without a GPU limit every GPU.
            - name: NVIDIA_VISIBLE_DEVICES
              value: void
            - name: FARM_HEARTBEAT_FILE
              value: /tmp/farm-heartbeat
            - name: AWS_SHARED_CREDENTIALS_FILE
              value: /run/secrets/farm-s3/credentials
          resources:
            requests:
              cpu: "4"
              memory: 8Gi
            limits:
              cpu: "4"
              memory: 16Gi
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
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data/3dpw
              subPath: 3dpw
              readOnly: true
            - name: data
              mountPath: /data/smpl
              subPath: smpl
              readOnly: true
            # The cloth tracks go to the output root's .farm/tracks/: the same volume
            # the render workers read them from.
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
        # Blender's per-job work directory.
        - name: scratch
          emptyDir:
            sizeLimit: 20Gi
        - name: redis-password
          secret:
            secretName: farm-redis-worker
        - name: s3-credentials
          secret:
            secretName: farm-s3
            optional: true
