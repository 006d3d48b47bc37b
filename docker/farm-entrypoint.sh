#!/bin/sh
# Entry point of both farm images (worker and control).
#
# Why a script and not a bare CMD: the settings arrive in three shapes that `farm`
# itself should not have to know about.
#   1. Secrets arrive as files (Docker/compose secrets under /run/secrets, Kubernetes
#      secret volumes). For each VAR in the list below, VAR_FILE names a file whose
#      content becomes VAR, so a password never sits in a compose file, `docker
#      inspect` output or a pod spec.
#   2. The Redis URL is assembled from host, port, database, user and password when
#      FARM_REDIS_URL is not given, percent-encoding the password so any generated
#      password works. The URL (password included) reaches `farm` only through the
#      environment variable FARM_REDIS_URL, never as `--redis URL`: a process's argv is
#      readable by every user of the host (/proc/PID/cmdline, `ps`), its environment
#      only by its own user. `farm worker` and `farm submit` read --redis from
#      FARM_REDIS_URL, and `farm dashboard`, `farm status` & co. fall back to it.
#   3. On a multi-GPU box, `docker compose up --scale worker=N` gives every replica
#      the same device request; Docker does not spread replicas over GPUs. With
#      FARM_GPU=auto each worker claims one GPU by an exclusive lock on a file in a
#      volume shared by the replicas (FARM_GPU_LOCK_DIR) and then sees only that GPU
#      (CUDA_VISIBLE_DEVICES), so N workers on an M-GPU box use N distinct GPUs. The
#      lock is held by the worker process itself and vanishes when it exits.
#   4. A worker takes the jobs of FARM_WORKER_STAGES: all (default: every queue,
#      combined jobs included), render (Cycles on its GPU: render and combined
#      jobs) or simulate (Blender's
#      cloth solver, CPU only). A simulation worker runs `--device cpu` whatever
#      FARM_DEVICE says (a Kubernetes ConfigMap may set it for every pod), claims no
#      GPU, passes no --gpu and sees no GPU (CUDA_VISIBLE_DEVICES empty), so it never
#      holds memory on a GPU that a render worker beside it uses. FARM_THREADS, when
#      set, caps Blender's CPU threads (`--threads`) for either kind. FARM_CONCURRENCY
#      (default 1) is how many jobs a GPU worker runs at once on its one GPU
#      (`--concurrency`): several render processes can keep a GPU busy while each does
#      its CPU part (scene build, compositing); `bench/gpu_check.sh` measures 1 to 3.
#   5. FARM_DEVICE=cpu makes a render worker of the CPU (a box or node pool without
#      GPUs): `--device cpu` and no --gpu (the renderer refuses a GPU index with the
#      CPU device), no GPU claimed and none visible, whatever FARM_GPU says.
#
# Usage: farm-entrypoint.sh worker | dashboard | <any farm subcommand and flags>
set -eu

die() {
    echo "farm-entrypoint: $*" >&2
    exit 64
}

# --- 1. VAR_FILE -> VAR ----------------------------------------------------------
for var in FARM_REDIS_URL FARM_REDIS_PASSWORD FARM_DASHBOARD_TOKEN \
    AWS_ACCESS_KEY_ID AWS_SECRET_ACCESS_KEY; do
    eval "file=\${${var}_FILE:-}"
    eval "direct=\${${var}:-}"
    if [ -n "$file" ]; then
        [ -z "$direct" ] || die "both $var and ${var}_FILE are set; set only one"
        [ -r "$file" ] || die "${var}_FILE=$file: the file does not exist or is not readable"
        value=$(cat "$file")
        [ -n "$value" ] || die "${var}_FILE=$file: the file is empty"
        export "$var=$value"
        unset "${var}_FILE"
    fi
done

# --- 2. the Redis URL --------------------------------------------------------------
if [ -z "${FARM_REDIS_URL:-}" ] && [ -n "${FARM_REDIS_HOST:-}" ]; then
    # FARM_REDIS_USER: the Redis ACL user of this component's role (farm-worker,
    # farm-operator, farm-submit: docker/redis-acl.sh), whose password is in
    # FARM_REDIS_PASSWORD(_FILE); without it the password is the default user's.
    auth=""
    if [ -n "${FARM_REDIS_PASSWORD:-}" ]; then
        auth="$(python3 -c 'import os, urllib.parse; q = lambda v: urllib.parse.quote(v, safe=""); print(q(os.environ.get("FARM_REDIS_USER", "")) + ":" + q(os.environ["FARM_REDIS_PASSWORD"]))')@"
    elif [ -n "${FARM_REDIS_USER:-}" ]; then
        die "FARM_REDIS_USER=$FARM_REDIS_USER needs its password: FARM_REDIS_PASSWORD_FILE"
    fi
    FARM_REDIS_URL="${FARM_REDIS_SCHEME:-redis}://${auth}${FARM_REDIS_HOST}:${FARM_REDIS_PORT:-6379}/${FARM_REDIS_DB:-0}"
    export FARM_REDIS_URL
fi
unset FARM_REDIS_PASSWORD

need_redis() {
    [ -n "${FARM_REDIS_URL:-}" ] ||
        die "no Redis: set FARM_REDIS_URL (or FARM_REDIS_URL_FILE), or FARM_REDIS_HOST with FARM_REDIS_PASSWORD_FILE"
    # farm reads it from the environment (see 2. above), so it must be exported.
    export FARM_REDIS_URL
}

# --- 3. one GPU per worker ----------------------------------------------------------
claim_gpu() {
    lock_dir=${FARM_GPU_LOCK_DIR:-/var/lock/farm-gpu}
    count=${FARM_GPU_COUNT:-}
    if [ -z "$count" ]; then
        command -v nvidia-smi >/dev/null 2>&1 ||
            die "FARM_GPU=auto needs nvidia-smi (NVIDIA_DRIVER_CAPABILITIES must include utility) or FARM_GPU_COUNT"
        count=$(nvidia-smi --list-gpus | grep -c '^GPU ' || true)
    fi
    case "$count" in '' | *[!0-9]*) die "FARM_GPU_COUNT must be a whole number, got '$count'" ;; esac
    [ "$count" -gt 0 ] || die "FARM_GPU=auto: no GPU is visible in this container"
    mkdir -p "$lock_dir" || die "FARM_GPU_LOCK_DIR=$lock_dir cannot be created"
    i=0
    while [ "$i" -lt "$count" ]; do
        # fd 9 stays open across the final exec: the worker process holds the lock.
        exec 9>"$lock_dir/gpu$i.lock"
        if flock -n 9; then
            FARM_GPU_CLAIMED=$i
            return 0
        fi
        exec 9>&-
        i=$((i + 1))
    done
    # A replica beyond the box's GPUs has nothing to do: it stops for good, with exit
    # status 0, which compose's `restart: on-failure` treats as final (a nonzero status
    # would restart it forever, each time to find the same GPUs taken).
    echo "farm-entrypoint: FARM_GPU=auto: all $count GPUs are taken by other workers (locks in $lock_dir); this replica stops; scale the workers to at most $count" >&2
    exit 0
}

case "${1:-}" in
worker)
    shift
    need_redis
    stages=${FARM_WORKER_STAGES:-all}
    case "$stages" in
    all | simulate | render) ;;
    *) die "FARM_WORKER_STAGES must be all, simulate or render, got '$stages'" ;;
    esac
    threads=${FARM_THREADS:-}
    case "$threads" in *[!0-9]*) die "FARM_THREADS must be a whole number, got '$threads'" ;; esac
    if [ -n "$threads" ]; then
        set -- --threads "$threads" "$@"
    fi
    concurrency=${FARM_CONCURRENCY:-1}
    case "$concurrency" in '' | *[!0-9]* | 0) die "FARM_CONCURRENCY must be a whole number >= 1, got '$concurrency'" ;; esac
    # Blender's per-job work files stay in the container (an emptyDir on Kubernetes),
    # not under the output root, which may be a network share or an object store.
    work_dir=${FARM_WORK_DIR:-/tmp/farm-work}
    if [ "$stages" = simulate ]; then
        # The cloth solver only: no GPU to claim, name or see.
        CUDA_VISIBLE_DEVICES=
        export CUDA_VISIBLE_DEVICES
        echo "farm-entrypoint: simulation worker on the CPU (FARM_DEVICE=${FARM_DEVICE:-unset} does not apply), threads ${threads:-auto}, work dir $work_dir" >&2
        # No --redis: farm reads FARM_REDIS_URL (exported above) from the environment.
        exec farm worker --stages simulate --device cpu --work-dir "$work_dir" "$@"
    fi
    device=${FARM_DEVICE:-optix}
    if [ "$concurrency" != 1 ]; then
        set -- --concurrency "$concurrency" "$@"
    fi
    if [ "$device" = cpu ]; then
        # A CPU render worker (FARM_DEVICE=cpu: a box or a node pool without GPUs). The
        # renderer refuses a CPU device with a GPU index, so no --gpu, whatever FARM_GPU
        # says (workers.yaml sets "0" for every pod), no GPU claim and no GPU in sight.
        CUDA_VISIBLE_DEVICES=
        export CUDA_VISIBLE_DEVICES
        echo "farm-entrypoint: worker for stages $stages on the CPU (FARM_GPU=${FARM_GPU:-unset} does not apply), threads ${threads:-auto}, work dir $work_dir" >&2
        # No --redis: farm reads FARM_REDIS_URL (exported above) from the environment.
        exec farm worker --stages "$stages" --device cpu --work-dir "$work_dir" "$@"
    fi
    gpu=${FARM_GPU:-0}
    if [ "$gpu" = auto ]; then
        claim_gpu
        CUDA_VISIBLE_DEVICES=$FARM_GPU_CLAIMED
        export CUDA_VISIBLE_DEVICES
        export FARM_GPU_CLAIMED
        gpu=0
    fi
    echo "farm-entrypoint: worker for stages $stages on device $device, gpu $gpu (CUDA_VISIBLE_DEVICES=${CUDA_VISIBLE_DEVICES:-all}), work dir $work_dir" >&2
    # No --redis: farm reads FARM_REDIS_URL (exported above) from the environment.
    exec farm worker --stages "$stages" --device "$device" --gpu "$gpu" --work-dir "$work_dir" "$@"
    ;;
dashboard)
    shift
    need_redis
    # No --redis, as for the worker: the ledger comes from FARM_REDIS_URL.
    exec farm dashboard --host "${FARM_DASHBOARD_HOST:-0.0.0.0}" --port "${FARM_DASHBOARD_PORT:-8080}" "$@"
    ;;
'')
    exec farm --help
    ;;
*)
    exec farm "$@"
    ;;
esac
