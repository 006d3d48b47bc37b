#!/bin/bash
# The production install of blanketgen-farm for a Slurm cluster: a virtual environment
# on the shared filesystem with what the workers, `farm submit` and the dashboard run,
# and nothing else. See deploy/slurm/README.md, step 1.
#
#   bash deploy/slurm/install.sh          # from the checkout on the shared filesystem
#
# Why not scripts/setup.sh: that is the developer set-up. It installs the test extra
# (pytest, linters, Playwright, a bundled rclone ...) that a render node never runs,
# and the apt packages of the test suite (redis-server, chromium).
#
# Why torch comes first, alone, from PyTorch's CPU index: pyproject.toml pins
# torch==2.13.0, and on Linux x86_64 PyPI resolves that pin to the CUDA build, which
# pulls several GB of nvidia-* wheels into every node's view of the shared filesystem.
# The farm needs torch only for SMPL skinning on the CPU (smplx); Cycles brings its own
# CUDA/OptiX code. Once 2.13.0+cpu is installed it satisfies the pin, so the project's
# own install (plain PyPI, no extra index that could shadow other packages) keeps it;
# the check at the end fails loudly if a CUDA build slipped in anyway. The same order
# as docker/worker.Dockerfile.
#
# Settings (environment variables):
#   FARM_HOME        the checkout (default: two folders above this script)
#   FARM_VENV        where the environment goes (default: $FARM_HOME/.venv, which is
#                    where farm-workers.sbatch looks)
#   PYTHON           the Python 3.11 to build it with (default: python3.11, e.g. after
#                    `module load python/3.11`)
#   TORCH_INDEX_URL  PyTorch's CPU wheel index, or a local mirror of it
set -euo pipefail

FARM_HOME=${FARM_HOME:-$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)}
FARM_VENV=${FARM_VENV:-$FARM_HOME/.venv}
PYTHON=${PYTHON:-python3.11}
# Must match the torch pin in pyproject.toml (tests/deploy/ checks it).
TORCH_VERSION=2.13.0
TORCH_INDEX_URL=${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}
# The X11/GL client libraries that the bpy module links against even though it never
# opens a window (Debian/Ubuntu names; the same list as docker/worker.Dockerfile).
BPY_SYSTEM_LIBS="libgl1 libglx0 libegl1 libsm6 libice6 libx11-6 libxext6 libxfixes3 libxi6 libxrender1 libxkbcommon0 libxxf86vm1"

die() {
    echo "install.sh: $*" >&2
    exit 1
}

[ -f "$FARM_HOME/pyproject.toml" ] || die "FARM_HOME=$FARM_HOME is not a blanketgen-farm checkout"
command -v "$PYTHON" >/dev/null 2>&1 || die "no $PYTHON on PATH (try \`module load python/3.11\`, or set PYTHON)"

if [ ! -x "$FARM_VENV/bin/python" ]; then
    "$PYTHON" -m venv "$FARM_VENV"
fi
pip=("$FARM_VENV/bin/python" -m pip)
"${pip[@]}" install --upgrade pip
# 1. torch alone, the CPU build.
"${pip[@]}" install "torch==$TORCH_VERSION" --index-url "$TORCH_INDEX_URL"
# 2. the project with its runtime dependencies (bpy included), no extras. Not
#    editable: the nodes run what was installed; run this again after `git pull`.
"${pip[@]}" install "$FARM_HOME"

"$FARM_VENV/bin/python" -c 'import sys, torch; sys.exit(torch.version.cuda is not None)' ||
    die "torch in $FARM_VENV is a CUDA build; reinstall it: ${pip[*]} install --force-reinstall torch==$TORCH_VERSION --index-url $TORCH_INDEX_URL"
if ! "$FARM_VENV/bin/python" -c 'import bpy' >/dev/null 2>&1; then
    die "bpy does not load on $(hostname): the X11/GL client libraries are missing. Ask the" \
        "admins to install them on every GPU node (Debian/Ubuntu: apt-get install $BPY_SYSTEM_LIBS;" \
        "see deploy/slurm/README.md for RHEL names), or run the workers in the Apptainer image (FARM_SIF)."
fi
"$FARM_VENV/bin/farm" --help >/dev/null
echo "install.sh: ready: $FARM_VENV (torch $TORCH_VERSION CPU, bpy, farm)"
