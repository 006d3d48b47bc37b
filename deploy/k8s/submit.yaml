# The submit Job's template: plan and enqueue a run from inside the cluster, with the
# same image, volumes, paths and settings as the workers (a job spec names the paths
# the planner saw, and the output root comes from the farm-settings ConfigMap, as the
# workers' does).
#
# Why a suspended CronJob and not a Job file beside the kustomization: this is part of
# kustomization.yaml, so `kustomize edit set image` (the README's registry step)
# rewrites its image like every other pod's, and it gets the namespace and labels the
# same way. A one-off Job file outside the kustomization kept pulling the unqualified
# blanketgen-farm/control:0.1.0 (kustomize cannot build an object with a generateName,
# so such a Job cannot join it). It never runs on its schedule (`suspend: true`); each
# submit is a Job of its own made from the template:
#   kubectl apply -k deploy/k8s              # after editing the run's arguments below
#   job=farm-submit-$(date +%Y%m%d-%H%M%S)
#   kubectl -n blanketgen-farm create job "$job" --from=cronjob/farm-submit
#   kubectl -n blanketgen-farm logs -f "job/$job"
# Submitting the same run again adds nothing, so a rerun is safe.
apiVersion: batch/v1
kind: CronJob
metadata:
  name: farm-submit
  labels:
    app.kubernetes.io/name: farm-submit
    app.kubernetes.io/part-of: blanketgen-farm
spec:
  # Never on a schedule: only `kubectl create job --from=cronjob/farm-submit`.
  suspend: true
  schedule: "0 0 1 1 *"
  concurrencyPolicy: Forbid
  # The Jobs made from it are its own; the controller keeps the last three of each
  # outcome, and ttlSecondsAfterFinished removes any after a day.
  successfulJobsHistoryLimit: 3
  failedJobsHistoryLimit: 3
  jobTemplate:
    metadata:
      labels:
        app.kubernetes.io/name: farm-submit
        app.kubernetes.io/part-of: blanketgen-farm
    spec:
      backoffLimit: 0
      ttlSecondsAfterFinished: 86400
      template:
        metadata:
          labels:
            app.kubernetes.io/name: farm-submit
            app.kubernetes.io/part-of: blanketgen-farm
        spec:
          restartPolicy: Never
          # No Kubernetes API token in the pod: nothing of the farm talks to the API
          # server, and a token a compromised job could read is a token it could use.
          automountServiceAccountToken: false
          securityContext:
            runAsNonRoot: true
            runAsUser: 1000
            runAsGroup: 1000
            # The container runtime's default syscall filter; planning needs nothing more.
            seccompProfile:
              type: RuntimeDefault
          containers:
            - name: submit
              # Pinned to the project's version (pyproject.toml): the planner and the
              # workers must be the same farm.
              image: blanketgen-farm/control:0.1.0
              # Through the image's entry point: `farm submit ...` with FARM_REDIS_URL built
              # from the password file (in the environment, not on the command line). No
              # --out: `farm submit` reads FARM_OUTPUT_ROOT, from farm-settings.
              # --split-stages: simulate jobs for farm-sim-workers, render jobs for the GPU
              # workers (which take render jobs only; a run submitted without it needs
              # FARM_WORKER_STAGES=all on them). The tracks go through the output root,
              # the shared volume or s3:// alike.
              args:
                - submit
                - /data/3dpw
                - --smpl
                - /data/smpl
                - --split-stages
                - --run
                - 3dpw-full
              # FARM_OUTPUT_ROOT, FARM_S3_ENDPOINT, ... (deploy/k8s/settings.yaml), the
              # same as the workers.
              envFrom:
                - configMapRef:
                    name: farm-settings
              env:
                - name: FARM_REDIS_HOST
                  value: farm-redis
                # This role's Redis ACL user and its own password (docker/redis-acl.sh): the pod
                # holds no other role's password.
                - name: FARM_REDIS_USER
                  value: farm-submit
                - name: FARM_REDIS_PASSWORD_FILE
                  value: /run/secrets/farm-redis-submit/password
                # For an s3:// output root: `farm submit` checks the bucket before planning.
                - name: AWS_SHARED_CREDENTIALS_FILE
                  value: /run/secrets/farm-s3/credentials
              # No setuid gain (no_new_privs) and no capabilities: planning needs none.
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
                - name: redis-password
                  mountPath: /run/secrets/farm-redis-submit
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
            - name: redis-password
              secret:
                secretName: farm-redis-submit
            - name: s3-credentials
              secret:
                secretName: farm-s3
                optional: true
