# The web dashboard (control image). Reachable only inside the cluster through the
# Service; operators use `kubectl -n blanketgen-farm port-forward svc/farm-dashboard
# 8080:8080`, or put their own authenticated Ingress in front. State-changing
# actions need the token from the Secret farm-dashboard (key: token):
#   kubectl -n blanketgen-farm create secret generic farm-dashboard \
#     --from-file=token=<(openssl rand -hex 24 | tr -d '\n')
# (--from-file, not --from-literal: a literal would sit in kubectl's argv, which every
# user of the machine can read.) networkpolicy.yaml says who may connect to it.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: farm-dashboard
  labels:
    app.kubernetes.io/name: farm-dashboard
    app.kubernetes.io/part-of: blanketgen-farm
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: farm-dashboard
  template:
    metadata:
      labels:
        app.kubernetes.io/name: farm-dashboard
        app.kubernetes.io/part-of: blanketgen-farm
    spec:
      # No Kubernetes API token in the pod: nothing of the farm talks to the API
      # server, and a token a compromised job could read is a token it could use.
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        # The container runtime's default syscall filter; a web app needs nothing more.
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: dashboard
          # Pinned to the project's version (pyproject.toml), never `latest`.
          image: blanketgen-farm/control:0.1.0
          # The image's entry point (docker/farm-entrypoint.sh) runs
          # `farm dashboard --host 0.0.0.0 --port 8080`, with the Redis URL in
          # FARM_REDIS_URL, not on the command line.
          args: ["dashboard"]
          # FARM_OUTPUT_ROOT, FARM_S3_ENDPOINT, ... (deploy/k8s/settings.yaml).
          envFrom:
            - configMapRef:
                name: farm-settings
          env:
            - name: FARM_REDIS_HOST
              value: farm-redis
            # This role's Redis ACL user and its own password (docker/redis-acl.sh): the pod
            # holds no other role's password.
            - name: FARM_REDIS_USER
              value: farm-operator
            - name: FARM_REDIS_PASSWORD_FILE
              value: /run/secrets/farm-redis-operator/password
            - name: FARM_DASHBOARD_TOKEN_FILE
              value: /run/secrets/farm-dashboard/token
            - name: FARM_DASHBOARD_HOST
              value: 0.0.0.0
            - name: FARM_DASHBOARD_PORT
              value: "8080"
            # The names browsers and Prometheus reach it by (the Service; add your
            # Ingress host): any other Host header is refused (DNS rebinding).
            - name: FARM_DASHBOARD_ALLOWED_HOSTS
              value: farm-dashboard farm-dashboard.blanketgen-farm.svc farm-dashboard.blanketgen-farm.svc.cluster.local
            - name: AWS_SHARED_CREDENTIALS_FILE
              value: /run/secrets/farm-s3/credentials
          ports:
            - name: http
              containerPort: 8080
          readinessProbe:
            tcpSocket:
              port: http
            periodSeconds: 10
          livenessProbe:
            tcpSocket:
              port: http
            initialDelaySeconds: 30
            periodSeconds: 30
          resources:
            requests:
              cpu: 250m
              memory: 512Mi
            limits:
              memory: 2Gi
          # No setuid gain (no_new_privs) and no capabilities: the dashboard needs none.
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: output
              mountPath: /farm/out
              readOnly: true
            - name: redis-password
              mountPath: /run/secrets/farm-redis-operator
              readOnly: true
            - name: dashboard-token
              mountPath: /run/secrets/farm-dashboard
              readOnly: true
            - name: s3-credentials
              mountPath: /run/secrets/farm-s3
              readOnly: true
      volumes:
        - name: output
          persistentVolumeClaim:
            claimName: farm-output
            readOnly: true
        - name: redis-password
          secret:
            secretName: farm-redis-operator
        - name: dashboard-token
          secret:
            secretName: farm-dashboard
        - name: s3-credentials
          secret:
            secretName: farm-s3
            optional: true
---
apiVersion: v1
kind: Service
metadata:
  name: farm-dashboard
  labels:
    app.kubernetes.io/name: farm-dashboard
    app.kubernetes.io/part-of: blanketgen-farm
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: farm-dashboard
  ports:
    - name: http
      port: 8080
      targetPort: http
