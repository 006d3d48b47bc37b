#!/bin/bash
# blanketgen-farm workers on a Slurm cluster: a job array, one GPU per array task, all
# pulling jobs from one Redis host and writing into the shared filesystem. Each task
# runs one GPU render worker (`farm worker --stages render`) and, beside it on the
# task's CPUs, FARM_SIM_WORKERS_PER_GPU simulation workers
# (`farm worker --stages simulate --device cpu`: Blender's cloth solver, which is the
# CPU-bound part; their cloth tracks go to the output root's .farm/tracks/ on the
# shared filesystem, where any render worker reads them). See deploy/slurm/README.md
# for a run end to end.
#
#   env -u FARM_REDIS_URL sbatch --array=0-7 deploy/slurm/farm-workers.sbatch   # 8 GPUs: 8 + 16 workers
#
# Settings (environment variables; sbatch passes the submitting shell's along, and
# slurmctld stores that environment with the job, on its state disk, where the Slurm
# admins can read it: so no password travels that way. The script reads the Redis
# password from your 0600 file here, inside the job):
#   FARM_HOME        the project checkout on the shared filesystem (default: the
#                    directory sbatch was run from)
#   FARM_VENV        its virtual environment (default: $FARM_HOME/.venv), made by
#                    deploy/slurm/install.sh
#   FARM_SIF         optional: an Apptainer image of docker/worker.Dockerfile; when
#                    set, the workers run inside it (`apptainer exec`, with `--nv`
#                    for the render worker only)
#   FARM_BIND        with FARM_SIF: the shared paths to bind (dataset, SMPL, output)
#   FARM_REDIS_HOST  the Redis host, with FARM_REDIS_PORT (6379), FARM_REDIS_DB (0)
#                    and FARM_REDIS_PASSWORD_FILE (default
#                    ~/.config/blanketgen-farm/redis_worker_password, readable by you
#                    only): the password of FARM_REDIS_USER (default farm-worker, the
#                    workers' Redis ACL user, docker/redis-acl.sh; empty: Redis's
#                    default user, for a Redis with `requirepass` only)
#   FARM_REDIS_URL   only a URL without a password (redis[s]://HOST:PORT/DB); one with
#                    a password is refused, as Slurm has stored it with the job: submit
#                    with `env -u FARM_REDIS_URL sbatch ...`
#   FARM_DEVICE      optix (default) | cuda | cpu: the render worker's device; cpu
#                    for CPU nodes (with `sbatch --gres=none`): no --gpu, no GPU seen
#   FARM_WORKER_STAGES  the GPU worker's stages: render (default: render jobs and
#                    the combined jobs of unsplit runs) | all (the simulations too)
#   FARM_SIM_WORKERS_PER_GPU  simulation workers beside each render worker (default
#                    2; 0 for none)
#   FARM_SIM_THREADS Blender's CPU threads per simulation worker (default: an equal
#                    share of the task's CPUs, SLURM_CPUS_PER_TASK / (workers + 1);
#                    0: Blender decides)
#
#SBATCH --job-name=farm-worker
#SBATCH --array=0-3
#SBATCH --ntasks=1
#SBATCH --gres=gpu:1
#SBATCH --cpus-per-task=8
#SBATCH --mem=32G
#SBATCH --time=24:00:00
# SIGTERM two minutes before the time limit: the worker hands its current job back
# (lease released, staging output removed) and another worker takes it at once.
#SBATCH --signal=B:TERM@120
#SBATCH --output=farm-worker-%A_%a.log
set -euo pipefail

FARM_HOME=${FARM_HOME:-${SLURM_SUBMIT_DIR:-$PWD}}
FARM_VENV=${FARM_VENV:-$FARM_HOME/.venv}
FARM_DEVICE=${FARM_DEVICE:-optix}
export FARM_DEVICE
render_stages=${FARM_WORKER_STAGES:-render}
sim_workers=${FARM_SIM_WORKERS_PER_GPU:-2}
sim_threads=${FARM_SIM_THREADS:-}

die() {
    echo "farm-workers.sbatch: $*" >&2
    exit 64
}

case "$render_stages" in
render | all) ;;
*) die "FARM_WORKER_STAGES must be render or all (the GPU worker's stages), got '$render_stages'" ;;
esac
case "$sim_workers" in
'' | *[!0-9]*) die "FARM_SIM_WORKERS_PER_GPU must be a whole number, got '$sim_workers'" ;;
esac
case "$sim_threads" in
*[!0-9]*) die "FARM_SIM_THREADS must be a whole number, got '$sim_threads'" ;;
esac
if [ -z "$sim_threads" ]; then
    sim_threads=0
    case "${SLURM_CPUS_PER_TASK:-}" in
    '' | *[!0-9]*) ;;
    *)
        # Uncapped, each worker's Blender may start a thread per core it sees: share
        # the task's CPUs out between the simulation workers and the render worker.
        sim_threads=$((SLURM_CPUS_PER_TASK / (sim_workers + 1)))
        [ "$sim_threads" -ge 1 ] || sim_threads=1
        ;;
    esac
fi

# --- the Redis URL ---------------------------------------------------------------
case "${FARM_REDIS_URL:-}" in
*://*@*)
    # Whatever came in the job's environment, slurmctld has stored with the job.
    die "FARM_REDIS_URL with a password came through sbatch's environment, which Slurm" \
        "stores with the job (readable by its admins): submit with" \
        "\`env -u FARM_REDIS_URL sbatch ...\` and FARM_REDIS_HOST set; the script reads" \
        "the password from FARM_REDIS_PASSWORD_FILE itself (and think of changing the password)"
    ;;
esac
if [ -z "${FARM_REDIS_URL:-}" ]; then
    [ -n "${FARM_REDIS_HOST:-}" ] || die "set FARM_REDIS_URL, or FARM_REDIS_HOST and a password file"
    password_file=${FARM_REDIS_PASSWORD_FILE:-$HOME/.config/blanketgen-farm/redis_worker_password}
    [ -r "$password_file" ] || die "FARM_REDIS_PASSWORD_FILE=$password_file is not readable"
    case "$(stat -c %a "$password_file")" in
    ?00) ;;
    *) die "$password_file is readable by others: chmod 600 it" ;;
    esac
    FARM_REDIS_PASSWORD=$(cat "$password_file")
    export FARM_REDIS_PASSWORD
    # Percent-encoded, so that any generated password fits in a URL.
    encoded=$("$FARM_VENV/bin/python" -c 'import os, urllib.parse; print(urllib.parse.quote(os.environ["FARM_REDIS_PASSWORD"], safe=""))' 2>/dev/null ||
        python3 -c 'import os, urllib.parse; print(urllib.parse.quote(os.environ["FARM_REDIS_PASSWORD"], safe=""))')
    unset FARM_REDIS_PASSWORD
    # The workers' own ACL user (least privilege): its password cannot pause a run or change
    # Redis's configuration. A hyphenated name needs no escaping in a URL.
    user=${FARM_REDIS_USER-farm-worker}
    case "$user" in *[!A-Za-z0-9_.-]*) die "FARM_REDIS_USER must match [A-Za-z0-9_.-]*, got '$user'" ;; esac
    FARM_REDIS_URL="${FARM_REDIS_SCHEME:-redis}://${user}:${encoded}@${FARM_REDIS_HOST}:${FARM_REDIS_PORT:-6379}/${FARM_REDIS_DB:-0}"
fi
# The URL carries the password, so it reaches the worker only through the environment
# (`farm worker` reads --redis from FARM_REDIS_URL): never as `--redis URL`, since a
# process's argv is readable by every user of the node (/proc/PID/cmdline, `ps`),
# its environment only by its own user.
export FARM_REDIS_URL

# --- node-local scratch ------------------------------------------------------------
# Blender's per-job work directory and the staging of a video live on the node's own
# disk, not on the shared filesystem; the heartbeat file the worker touches too.
scratch_root=${SLURM_TMPDIR:-${TMPDIR:-/tmp}}
TMPDIR="$scratch_root/farm-${SLURM_JOB_ID:-local}-${SLURM_ARRAY_TASK_ID:-0}"
mkdir -p "$TMPDIR"
export TMPDIR
export FARM_HEARTBEAT_FILE="$TMPDIR/farm-heartbeat"
trap 'rm -rf "$TMPDIR"' EXIT

# Slurm exposes the allotted GPU alone (CUDA_VISIBLE_DEVICES), so it is GPU 0 here. A
# CPU render worker (FARM_DEVICE=cpu, on a CPU node) names no GPU and sees none.
export CUDA_DEVICE_ORDER=PCI_BUS_ID
# The render worker's GPU flag is the script's positional arguments ("$@").
set -- --gpu 0
nv_args=(--nv)
if [ "$FARM_DEVICE" = cpu ]; then
    set --
    nv_args=()
    CUDA_VISIBLE_DEVICES=''
    export CUDA_VISIBLE_DEVICES
fi
echo "farm-workers.sbatch: task ${SLURM_ARRAY_TASK_ID:-0} of job ${SLURM_ARRAY_JOB_ID:-?} on $(hostname)," \
    "render worker ($render_stages) on device $FARM_DEVICE, CUDA_VISIBLE_DEVICES=${CUDA_VISIBLE_DEVICES:-unset};" \
    "$sim_workers simulation workers on the CPU, threads $sim_threads each" >&2

# The ledger and the dashboard name the workers after their node and array task, so a
# worker's row leads straight to its Slurm log; a simulation worker adds -sim<i>.
worker_name="$(hostname -s)-slurm${SLURM_ARRAY_JOB_ID:-${SLURM_JOB_ID:-0}}_${SLURM_ARRAY_TASK_ID:-0}"

# Every worker runs in the background of this shell (not exec'd, so the EXIT trap
# above cleans the scratch directory) and SIGTERM from Slurm is passed on to each. Set
# up before the first one starts, so that a signal that arrives meanwhile stops them
# all.
pids=()
stopping=0
signalled=0
stop_workers() {
    if [ "${#pids[@]}" -gt 0 ]; then
        kill -TERM "${pids[@]}" 2>/dev/null || true
    fi
}
trap 'signalled=1; stopping=1; stop_workers' TERM INT

# The render worker sees the task's GPU. A simulation worker sees none
# (CUDA_VISIBLE_DEVICES empty; no --nv in Apptainer), has its own heartbeat file and
# work directory, and caps Blender's CPU threads at its share of the task.
if [ -n "${FARM_SIF:-}" ]; then
    [ -r "$FARM_SIF" ] || die "FARM_SIF=$FARM_SIF is not readable"
    command -v apptainer >/dev/null 2>&1 || die "FARM_SIF is set but apptainer is not on PATH"
    # Apptainer passes the host environment in, but a variable the image sets (the
    # worker image sets FARM_HEARTBEAT_FILE) wins over the host's, and a site may
    # run with --cleanenv. APPTAINERENV_<NAME> sets <NAME> inside the container in
    # every case, and keeps the URL out of argv (`--env NAME=VALUE` would not).
    export APPTAINERENV_FARM_REDIS_URL="$FARM_REDIS_URL"
    export APPTAINERENV_FARM_HEARTBEAT_FILE="$FARM_HEARTBEAT_FILE"
    export APPTAINERENV_TMPDIR="$TMPDIR"
    apptainer exec ${nv_args[@]+"${nv_args[@]}"} --bind "$TMPDIR" ${FARM_BIND:+--bind "$FARM_BIND"} "$FARM_SIF" \
        farm worker --stages "$render_stages" --device "$FARM_DEVICE" "$@" \
        --name "$worker_name" --work-dir "$TMPDIR/work" &
    pids+=("$!")
    for ((i = 1; i <= sim_workers; i++)); do
        mkdir -p "$TMPDIR/sim$i"
        APPTAINERENV_FARM_HEARTBEAT_FILE="$TMPDIR/sim$i/farm-heartbeat" \
            apptainer exec --bind "$TMPDIR" ${FARM_BIND:+--bind "$FARM_BIND"} "$FARM_SIF" \
            farm worker --stages simulate --device cpu --threads "$sim_threads" \
            --name "$worker_name-sim$i" --work-dir "$TMPDIR/sim$i/work" &
        pids+=("$!")
    done
else
    [ -x "$FARM_VENV/bin/farm" ] || die "no farm in $FARM_VENV (run deploy/slurm/install.sh in $FARM_HOME, or set FARM_VENV)"
    "$FARM_VENV/bin/farm" worker --stages "$render_stages" --device "$FARM_DEVICE" "$@" \
        --name "$worker_name" --work-dir "$TMPDIR/work" &
    pids+=("$!")
    for ((i = 1; i <= sim_workers; i++)); do
        mkdir -p "$TMPDIR/sim$i"
        FARM_HEARTBEAT_FILE="$TMPDIR/sim$i/farm-heartbeat" CUDA_VISIBLE_DEVICES='' \
            "$FARM_VENV/bin/farm" worker --stages simulate --device cpu --threads "$sim_threads" \
            --name "$worker_name-sim$i" --work-dir "$TMPDIR/sim$i/work" &
        pids+=("$!")
    done
fi
[ "$stopping" = 0 ] || stop_workers

# wait_for PID: returns the worker's exit status once it has exited. A trapped signal
# makes `wait` return early (status > 128) while the worker is still handing its job
# back: wait again, for the worker's own exit status.
wait_for() {
    local rc
    while :; do
        signalled=0
        rc=0
        wait "$1" || rc=$?
        [ "$signalled" = 1 ] || return "$rc"
    done
}

# The task lives as long as its render worker (pids[0]): once that exits (after
# SIGTERM, or on its own, e.g. when its GPU fails the device probe), the simulation
# workers are stopped too, and each hands its job back, so a GPU allocation never
# idles. A worker leaves `pids` once reaped, so that no signal goes to a reused pid.
# The task's exit status is the render worker's; a simulation worker's failure is
# logged (one stopped while it was still starting dies of the SIGTERM: no job lost).
status=0
wait_for "${pids[0]}" || status=$?
pids=("${pids[@]:1}")
stop_workers
i=1
while [ "${#pids[@]}" -gt 0 ]; do
    rc=0
    wait_for "${pids[0]}" || rc=$?
    pids=("${pids[@]:1}")
    [ "$rc" = 0 ] || echo "farm-workers.sbatch: simulation worker $i exited with status $rc" >&2
    i=$((i + 1))
done
exit "$status"
