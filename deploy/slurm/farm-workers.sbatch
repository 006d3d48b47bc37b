#!/bin/bash
# blanketgen-farm render workers on a Slurm cluster: a job array, one `farm worker`
# per array task, one GPU per task, all pulling jobs from one Redis host and writing
# into the shared filesystem. See deploy/slurm/README.md for a run end to end.
#
#   sbatch --array=0-7 deploy/slurm/farm-workers.sbatch      # 8 workers
#
# Settings (environment variables; sbatch passes the submitting shell's along):
#   FARM_HOME        the project checkout on the shared filesystem (default: the
#                    directory sbatch was run from)
#   FARM_VENV        its virtual environment (default: $FARM_HOME/.venv), made by
#                    deploy/slurm/install.sh
#   FARM_SIF         optional: an Apptainer image of docker/worker.Dockerfile; when
#                    set, the worker runs inside it (`apptainer exec --nv`)
#   FARM_BIND        with FARM_SIF: the shared paths to bind (dataset, SMPL, output)
#   FARM_REDIS_URL   redis[s]://:PASSWORD@HOST:PORT/DB, or instead:
#   FARM_REDIS_HOST  with FARM_REDIS_PORT (6379), FARM_REDIS_DB (0) and
#   FARM_REDIS_PASSWORD_FILE (default ~/.config/blanketgen-farm/redis_password,
#                    readable by you only)
#   FARM_DEVICE      optix (default) | cuda | cpu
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

die() {
    echo "farm-workers.sbatch: $*" >&2
    exit 64
}

# --- the Redis URL ---------------------------------------------------------------
if [ -z "${FARM_REDIS_URL:-}" ]; then
    [ -n "${FARM_REDIS_HOST:-}" ] || die "set FARM_REDIS_URL, or FARM_REDIS_HOST and a password file"
    password_file=${FARM_REDIS_PASSWORD_FILE:-$HOME/.config/blanketgen-farm/redis_password}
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
    FARM_REDIS_URL="${FARM_REDIS_SCHEME:-redis}://:${encoded}@${FARM_REDIS_HOST}:${FARM_REDIS_PORT:-6379}/${FARM_REDIS_DB:-0}"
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

# Slurm exposes the allotted GPU alone (CUDA_VISIBLE_DEVICES), so it is GPU 0 here.
export CUDA_DEVICE_ORDER=PCI_BUS_ID
echo "farm-workers.sbatch: task ${SLURM_ARRAY_TASK_ID:-0} of job ${SLURM_ARRAY_JOB_ID:-?} on $(hostname)," \
    "device $FARM_DEVICE, CUDA_VISIBLE_DEVICES=${CUDA_VISIBLE_DEVICES:-unset}" >&2

# The ledger and the dashboard name the worker after its node and array task, so a
# worker's row leads straight to its Slurm log.
worker_name="$(hostname -s)-slurm${SLURM_ARRAY_JOB_ID:-${SLURM_JOB_ID:-0}}_${SLURM_ARRAY_TASK_ID:-0}"

# The worker runs in the foreground (not exec'd, so the trap above cleans the
# scratch directory) and SIGTERM from Slurm is passed on to it.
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
    apptainer exec --nv --bind "$TMPDIR" ${FARM_BIND:+--bind "$FARM_BIND"} "$FARM_SIF" \
        farm worker --device "$FARM_DEVICE" --gpu 0 \
        --name "$worker_name" --work-dir "$TMPDIR/work" &
else
    [ -x "$FARM_VENV/bin/farm" ] || die "no farm in $FARM_VENV (run deploy/slurm/install.sh in $FARM_HOME, or set FARM_VENV)"
    "$FARM_VENV/bin/farm" worker --device "$FARM_DEVICE" --gpu 0 \
        --name "$worker_name" --work-dir "$TMPDIR/work" &
fi
worker=$!
signalled=0
trap 'signalled=1; kill -TERM "$worker" 2>/dev/null || true' TERM INT
# A trapped signal makes `wait` return early (status > 128) while the worker is still
# handing its job back: wait again for the worker's own exit status.
status=0
wait "$worker" || status=$?
while [ "$signalled" = 1 ]; do
    signalled=0
    status=0
    wait "$worker" || status=$?
done
exit "$status"
