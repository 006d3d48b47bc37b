# blanketgen-farm as a cluster in a box: Redis, the dashboard, N GPU render workers
# and the CPU simulation workers beside them.
#
#   cd docker && docker compose up -d --build --scale worker=N
#   docker compose run --rm cli submit ...        # the CLI, same image as the dashboard
#
# Two kinds of worker, one image (the worker image: the control image has no bpy):
#   worker      one per GPU, `farm worker --stages render`: Cycles renders from the
#               cloth tracks, and the combined jobs of runs submitted without split
#               stages (FARM_WORKER_STAGES=all takes the simulations too).
#   sim-worker  FARM_SIM_WORKERS replicas (default 2), no GPU,
#               `farm worker --stages simulate --device cpu`: Blender's cloth solver,
#               which writes the tracks into the output root's .farm/tracks/.
#
# Settings come from the environment or docker/.env (copy docker/env.example); the
# README's deployment section walks through them. Every service mounts the dataset,
# the SMPL models and the output root at the same paths (/data/3dpw, /data/smpl,
# /farm/out), because a job spec planned by `farm submit` names those paths and a
# worker opens them as they are.
name: blanketgen-farm

# Tagged with the project's version (pyproject.toml), not `latest`: the images that
# `docker compose build` makes are the ones deploy/k8s and Apptainer name, and boxes
# that pull from a registry all run the same farm.
x-images:
  worker-image: &worker-image ${FARM_IMAGE_PREFIX:-blanketgen-farm}/worker:${FARM_IMAGE_TAG:-0.1.0}
  control-image: &control-image ${FARM_IMAGE_PREFIX:-blanketgen-farm}/control:${FARM_IMAGE_TAG:-0.1.0}

# Settings every farm process shares. Each service logs in to Redis as its role's ACL
# user (docker/redis-acl.sh: farm-worker, farm-operator, farm-submit), with FARM_REDIS_USER
# and that role's password secret in FARM_REDIS_PASSWORD_FILE, set per service below;
# the entry point (docker/farm-entrypoint.sh) builds FARM_REDIS_URL from them. No
# service but Redis holds another role's password.
x-farm-env: &farm-env
  # The compose service, or another box's Redis for workers added elsewhere.
  FARM_REDIS_HOST: ${FARM_REDIS_HOST:-redis}
  FARM_REDIS_PORT: ${FARM_REDIS_PORT:-6379}
  # The ledger's key prefix and the Celery queue: Redis's ACL users are limited to
  # these keys, so Redis's start command reads the same two.
  FARM_KEY_PREFIX: ${FARM_KEY_PREFIX:-bg}
  FARM_QUEUE: ${FARM_QUEUE:-blanketgen}
  # A path under /farm/out, or an object store URL (s3://bucket/prefix).
  FARM_OUTPUT_ROOT: ${FARM_OUTPUT_ROOT:-/farm/out}
  # For s3:// output roots: the S3-compatible endpoint and the credentials file (the
  # aws_credentials secret, in the AWS shared-credentials format; empty when unused).
  FARM_S3_ENDPOINT: ${FARM_S3_ENDPOINT:-}
  AWS_SHARED_CREDENTIALS_FILE: /run/secrets/aws_credentials
  AWS_DEFAULT_REGION: ${AWS_DEFAULT_REGION:-us-east-1}

# What both kinds of worker share: the image, the secrets, the way they stop.
x-worker: &worker-base
  image: *worker-image
  build:
    context: ..
    dockerfile: docker/worker.Dockerfile
  # The image's entry point (docker/farm-entrypoint.sh) runs `farm worker` with the
  # stages, device and GPU from the environment below.
  command: ["worker"]
  secrets:
    - redis_worker_password
    - aws_credentials
  # SIGTERM makes the worker hand its current job back (Blender killed, staging
  # output removed, lease released); the worker gives Celery up to 60 s for that, so
  # Docker waits 90 s before SIGKILL.
  stop_signal: SIGTERM
  stop_grace_period: 90s
  depends_on:
    redis:
      condition: service_healthy
  # on-failure, not unless-stopped: a crash or a failed device probe (exit 2) is
  # restarted, with Docker's growing back-off; a worker that ends on purpose exits 0
  # and stays stopped: a GPU worker replica beyond the box's GPUs (farm-entrypoint.sh:
  # "all N GPUs are taken") and a worker told to stop.
  restart: on-failure
  security_opt:
    - no-new-privileges:true

x-data-volumes:
  - &dataset-ro
    type: bind
    source: ${FARM_DATASET_DIR:?set FARM_DATASET_DIR to the 3DPW root on the host}
    target: /data/3dpw
    read_only: true
  - &smpl-ro
    type: bind
    source: ${FARM_SMPL_DIR:?set FARM_SMPL_DIR to the folder with the SMPL model files}
    target: /data/smpl
    read_only: true
  # The output root's host folder. Needed for a path output root (the default,
  # /farm/out); with FARM_OUTPUT_ROOT=s3://... nothing is written there, so it defaults
  # to an empty docker/out (created when missing) instead of refusing to start.
  - &output-rw
    type: bind
    source: ${FARM_OUTPUT_DIR:-./out}
    target: /farm/out
    bind:
      create_host_path: true

services:
  redis:
    # An exact release, not a moving tag: the ledger's on-disk format (AOF, RDB) must
    # not change under a restart. The same tag as deploy/k8s/redis.yaml.
    image: redis:7.4.2-bookworm
    # The official entry point drops to the redis user. The ACL users (least privilege: one
    # per role, only the commands and keys that role uses; `default` is the admin) are written
    # after the static config by docker/redis-acl.sh from the four password secrets,
    # as hashes, so no password appears in this file or in the generated config.
    entrypoint:
      - sh
      - -c
      - >-
        umask 077 &&
        printf 'include /usr/local/etc/redis/redis.conf\nmaxmemory %s\n' "$${FARM_REDIS_MAXMEMORY:-3gb}" > /tmp/redis.conf &&
        sh /usr/local/etc/redis/redis-acl.sh /run/secrets/redis_admin_password /run/secrets/redis_worker_password /run/secrets/redis_operator_password /run/secrets/redis_submit_password >> /tmp/redis.conf &&
        chown redis /tmp/redis.conf &&
        exec docker-entrypoint.sh redis-server /tmp/redis.conf --dir /data
    environment:
      # A memory cap under the container's limit: a full Redis then refuses writes
      # (noeviction, redis.conf) instead of being OOM-killed; without it maxmemory is 0,
      # no limit, and noeviction never applies.
      FARM_REDIS_MAXMEMORY: ${FARM_REDIS_MAXMEMORY:-3gb}
      FARM_KEY_PREFIX: ${FARM_KEY_PREFIX:-bg}
      FARM_QUEUE: ${FARM_QUEUE:-blanketgen}
    mem_limit: ${FARM_REDIS_MEM_LIMIT:-4g}
    security_opt:
      - no-new-privileges:true
    secrets:
      - redis_admin_password
      - redis_worker_password
      - redis_operator_password
      - redis_submit_password
    configs:
      - source: redis_conf
        target: /usr/local/etc/redis/redis.conf
      - source: redis_acl
        target: /usr/local/etc/redis/redis-acl.sh
    volumes:
      - redis-data:/data
    # Published on loopback only, for `farm status` on the host and an SSH tunnel from
    # other boxes; set FARM_REDIS_BIND to a private interface to add remote workers.
    ports:
      - ${FARM_REDIS_BIND:-127.0.0.1}:${FARM_REDIS_HOST_PORT:-6379}:6379
    healthcheck:
      test:
        - CMD-SHELL
        - REDISCLI_AUTH="$$(cat /run/secrets/redis_admin_password)" redis-cli --user admin ping | grep -q PONG
      interval: 5s
      timeout: 3s
      retries: 20
    stop_grace_period: 30s
    restart: unless-stopped

  dashboard:
    image: *control-image
    build:
      context: ..
      dockerfile: docker/control.Dockerfile
    command: ["dashboard"]
    security_opt:
      - no-new-privileges:true
    environment:
      <<: *farm-env
      FARM_DASHBOARD_HOST: 0.0.0.0
      FARM_DASHBOARD_PORT: "8080"
      # Actions that change state need this token (the dashboard_token secret).
      FARM_DASHBOARD_TOKEN_FILE: /run/secrets/dashboard_token
      # The operator's Redis user: status, requeue, exclude, pause, cancel, priority.
      FARM_REDIS_USER: farm-operator
      FARM_REDIS_PASSWORD_FILE: /run/secrets/redis_operator_password
    secrets:
      - redis_operator_password
      - dashboard_token
      - aws_credentials
    volumes:
      - <<: *output-rw
        read_only: true
    # Reachable only where FARM_DASHBOARD_BIND says: loopback by default (use an SSH
    # tunnel), or a private interface of this box.
    ports:
      - ${FARM_DASHBOARD_BIND:-127.0.0.1}:${FARM_DASHBOARD_HOST_PORT:-8080}:8080
    depends_on:
      redis:
        condition: service_healthy
    restart: unless-stopped

  # GPU render workers: `docker compose up --scale worker=N`, one per GPU.
  worker:
    <<: *worker-base
    environment:
      <<: *farm-env
      FARM_REDIS_USER: farm-worker
      FARM_REDIS_PASSWORD_FILE: /run/secrets/redis_worker_password
      # render: the render jobs of split runs (<queue>.render) and the combined jobs
      # of unsplit runs (<queue>), never a simulation, so the GPU never waits on a
      # cloth solver. all: every queue, for a box without simulation workers
      # (FARM_SIM_WORKERS=0).
      FARM_WORKER_STAGES: ${FARM_WORKER_STAGES:-render}
      FARM_DEVICE: ${FARM_DEVICE:-optix}
      # `auto`: each replica claims a distinct GPU of this box (see farm-entrypoint.sh);
      # Docker would otherwise hand every replica of `--scale` the same GPU.
      FARM_GPU: ${FARM_GPU:-auto}
      FARM_GPU_LOCK_DIR: /var/lock/farm-gpu
      FARM_HEARTBEAT_FILE: /tmp/farm-heartbeat
    volumes:
      - *dataset-ro
      - *smpl-ro
      - *output-rw
      - gpu-locks:/var/lock/farm-gpu
    # Every worker asks for the box's NVIDIA GPUs and renders on the one it claimed.
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu]

  # CPU simulation workers: Blender's cloth solver for the simulate jobs of split runs
  # (<queue>.simulate), writing each cloth track into the output root's .farm/tracks/,
  # where a render worker reads it. No GPU reservation; FARM_SIM_WORKERS replicas
  # (or `--scale sim-worker=N`), `0` for none.
  sim-worker:
    <<: *worker-base
    environment:
      <<: *farm-env
      FARM_REDIS_USER: farm-worker
      FARM_REDIS_PASSWORD_FILE: /run/secrets/redis_worker_password
      # The entry point runs `farm worker --stages simulate --device cpu`, with no
      # --gpu and no GPU claim.
      FARM_WORKER_STAGES: simulate
      FARM_DEVICE: cpu
      # Blender's CPU threads per simulation worker: keep it at the CPU limit below
      # (FARM_SIM_CPUS, both 4 by default), so the replicas and the render workers
      # share the box's cores instead of each counting all of them.
      FARM_THREADS: ${FARM_SIM_THREADS:-4}
      # Should Docker's default runtime be nvidia, it still hands this container no GPU.
      NVIDIA_VISIBLE_DEVICES: void
      FARM_HEARTBEAT_FILE: /tmp/farm-heartbeat
    volumes:
      - *dataset-ro
      - *smpl-ro
      - *output-rw
    deploy:
      replicas: ${FARM_SIM_WORKERS:-2}
      # Each replica's share of the box (the cloth solver uses every core it may run on).
      resources:
        limits:
          cpus: "${FARM_SIM_CPUS:-4}"

  # The operator's command line: `docker compose run --rm cli <farm subcommand> ...`.
  cli:
    image: *control-image
    build:
      context: ..
      dockerfile: docker/control.Dockerfile
    profiles: ["cli"]
    security_opt:
      - no-new-privileges:true
    environment:
      <<: *farm-env
      # The operator's Redis user (as the dashboard's); `farm submit` here works too,
      # the `submit` service below does it with the submit user's fewer rights.
      FARM_REDIS_USER: farm-operator
      FARM_REDIS_PASSWORD_FILE: /run/secrets/redis_operator_password
    secrets:
      - redis_operator_password
      - aws_credentials
    volumes:
      - *dataset-ro
      - *smpl-ro
      - *output-rw
      - type: bind
        source: ${FARM_EXPORT_DIR:-./export}
        target: /farm/export
    depends_on:
      redis:
        condition: service_healthy


  # Submitting runs with the submit user (no pause, exclude or priority changes):
  # `docker compose run --rm submit submit ...` (automation that only submits).
  submit:
    image: *control-image
    build:
      context: ..
      dockerfile: docker/control.Dockerfile
    profiles: ["cli"]
    security_opt:
      - no-new-privileges:true
    environment:
      <<: *farm-env
      FARM_REDIS_USER: farm-submit
      FARM_REDIS_PASSWORD_FILE: /run/secrets/redis_submit_password
    secrets:
      - redis_submit_password
      - aws_credentials
    volumes:
      - *dataset-ro
      - *smpl-ro
      - *output-rw
      - type: bind
        source: ${FARM_EXPORT_DIR:-./export}
        target: /farm/export
    depends_on:
      redis:
        condition: service_healthy

volumes:
  redis-data:
  gpu-locks:

configs:
  redis_conf:
    file: ./redis.conf
  redis_acl:
    file: ./redis-acl.sh

# One Redis password per role (docker/redis-acl.sh): `admin` is for whoever operates
# Redis itself (redis-cli, backups) and only Redis's container holds it.
secrets:
  redis_admin_password:
    file: ${FARM_SECRETS_DIR:-./secrets}/redis_admin_password
  redis_worker_password:
    file: ${FARM_SECRETS_DIR:-./secrets}/redis_worker_password
  redis_operator_password:
    file: ${FARM_SECRETS_DIR:-./secrets}/redis_operator_password
  redis_submit_password:
    file: ${FARM_SECRETS_DIR:-./secrets}/redis_submit_password
  dashboard_token:
    file: ${FARM_SECRETS_DIR:-./secrets}/dashboard_token
  aws_credentials:
    file: ${FARM_SECRETS_DIR:-./secrets}/aws_credentials
