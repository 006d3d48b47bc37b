# Redis for the farm: job ledger and Celery broker, one replica with a persistent
# volume (append-only file, noeviction; the config is a byte-identical copy of
# docker/redis.conf). The password comes from the Secret farm-redis (key: password),
# created by the operator, never stored here:
#   kubectl -n blanketgen-farm create secret generic farm-redis \
#     --from-file=password=<(openssl rand -hex 32 | tr -d '\n')
# (--from-file, not --from-literal: a literal would sit in kubectl's argv, which every
# user of the machine can read.) Only the farm's own pods may connect to it
# (networkpolicy.yaml).
apiVersion: v1
kind: ConfigMap
metadata:
  name: farm-redis-config
  labels:
    app.kubernetes.io/name: farm-redis
    app.kubernetes.io/part-of: blanketgen-farm
data:
  redis.conf: |
    # Redis for the farm: the job ledger and the Celery broker.
    #
    # The password is not in this file: the start command appends `requirepass` from the
    # redis_password secret (compose) or the farm-redis Secret (Kubernetes).
    # deploy/k8s/redis.yaml carries a byte-identical copy (tests/test_deploy_files.py).

    # Reachable on the container network; the password guards it, and the published
    # host port is bound to loopback unless the operator says otherwise.
    #
    # No `bind` line, on purpose: without one, Redis listens on every IPv4 and IPv6
    # address and carries on with IPv4 alone where the kernel has no IPv6, in every
    # version. Redis 6.2 and newer spell that default `bind * -::*`, but Redis 6.0 (Debian
    # 11, Ubuntu 22.04) does not know `*` or the `-` prefix and fails to start with it;
    # `bind 0.0.0.0` would work there but drop IPv6 (IPv6-only or dual-stack clusters).
    # To listen on fewer addresses (a Slurm service host with a public interface), add a
    # `bind <private address>` line after the `include` of this file.
    # tests/test_deploy_files.py checks that every directive here is one Redis 6.0 knows.
    port 6379
    protected-mode yes

    # Append-only persistence: a lost push is a lost task and a lost ack a finished job
    # delivered again; `everysec` loses at most about a second on a crash. RDB snapshots
    # stay on as a compact backup.
    #
    # No `dir` line: whoever starts Redis names its data directory after this file,
    # compose and Kubernetes with `--dir /data` (their volume) on the command line, the
    # Slurm how-to with a `dir` line after its `include`. A `dir` here would be applied
    # while the file is read, and Redis exits on a missing directory (`FATAL CONFIG FILE
    # ERROR ... 'dir /data' No such file or directory`) before a later `dir` can
    # replace it: on a Slurm service host, which has no /data.
    appendonly yes
    appendfsync everysec
    appendfilename "appendonly.aof"
    save 900 1
    save 300 100

    # Never evict: evicting kombu's bindings or ledger keys silently loses jobs. A full
    # Redis refuses writes instead, which the farm reports as an infrastructure failure.
    maxmemory-policy noeviction
---
# The stable name workers and the dashboard connect to: farm-redis:6379.
apiVersion: v1
kind: Service
metadata:
  name: farm-redis
  labels:
    app.kubernetes.io/name: farm-redis
    app.kubernetes.io/part-of: blanketgen-farm
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: farm-redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
---
# Governing (headless) service of the StatefulSet.
apiVersion: v1
kind: Service
metadata:
  name: farm-redis-headless
  labels:
    app.kubernetes.io/name: farm-redis
    app.kubernetes.io/part-of: blanketgen-farm
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: farm-redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: farm-redis
  labels:
    app.kubernetes.io/name: farm-redis
    app.kubernetes.io/part-of: blanketgen-farm
spec:
  serviceName: farm-redis-headless
  # The ledger's claim outlives the StatefulSet (deleted or scaled to 0): `kubectl
  # delete -k deploy/k8s` keeps the ledger, and applying again finds it.
  persistentVolumeClaimRetentionPolicy:
    whenDeleted: Retain
    whenScaled: Retain
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: farm-redis
  template:
    metadata:
      labels:
        app.kubernetes.io/name: farm-redis
        app.kubernetes.io/part-of: blanketgen-farm
    spec:
      # Redis flushes its append-only file on SIGTERM; give it time.
      terminationGracePeriodSeconds: 60
      # No Kubernetes API token in the pod: nothing of the farm talks to the API
      # server, and a token a compromised job could read is a token it could use.
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
        runAsGroup: 999
        fsGroup: 999
        # The container runtime's default syscall filter; Redis needs nothing more.
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: redis
          # An exact release, not a moving tag: the ledger's on-disk format (AOF,
          # RDB) must not change under a restart. The same tag as docker/compose.yaml.
          image: redis:7.4.2-bookworm
          # The static config is included, then a memory cap under the container's
          # limit (a full Redis refuses writes instead of being OOM-killed) and the
          # password from the Secret, in a file only this container can read. `$$` is
          # Kubernetes' escape for a literal `$`.
          command:
            - sh
            - -c
            - >-
              umask 077 &&
              printf 'include /usr/local/etc/redis/redis.conf\nmaxmemory 3gb\nrequirepass %s\n'
              "$$(cat /run/secrets/farm-redis/password)" > /tmp/redis.conf &&
              exec redis-server /tmp/redis.conf --dir /data
          ports:
            - name: redis
              containerPort: 6379
          readinessProbe:
            exec:
              command:
                - sh
                - -c
                - REDISCLI_AUTH="$(cat /run/secrets/farm-redis/password)" redis-cli ping | grep -q PONG
            periodSeconds: 5
            timeoutSeconds: 3
          livenessProbe:
            tcpSocket:
              port: redis
            initialDelaySeconds: 30
            periodSeconds: 15
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
            limits:
              memory: 4Gi
          # No setuid gain (no_new_privs) and no capabilities: Redis needs none here.
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
            - name: config
              mountPath: /usr/local/etc/redis
              readOnly: true
            - name: password
              mountPath: /run/secrets/farm-redis
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: farm-redis-config
        - name: password
          secret:
            secretName: farm-redis
            defaultMode: 0400
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 1Mi
  volumeClaimTemplates:
    - metadata:
        name: data
        labels:
          app.kubernetes.io/name: farm-redis
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            # 100,000 jobs with their event history fit in a few GiB; the AOF is
            # rewritten in place, so leave room for two copies.
            storage: 20Gi
