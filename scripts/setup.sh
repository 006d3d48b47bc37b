#!/usr/bin/env bash
# Set up everything blanketgen-farm needs on a fresh Debian machine, idempotently:
# system packages (Redis server, Chromium for the dashboard tests, Slurm and munge for
# tests/test_slurm_cluster.py, which starts a single-node cluster of its own; Prometheus
# for the promtool that tests/test_alert_rules.py checks deploy/monitoring/ with; faketime,
# whose libfaketime runs tests/test_clock_skew.py's workers minutes off), a virtual
# environment in .venv with the CPU build of torch (installed before smplx so that a
# multi-GB CUDA build is not pulled in), and the project itself with its test extras.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null 2>&1 || PYTHON=python3

apt_packages=(redis-server chromium slurm-wlm munge prometheus faketime)
missing=()
for p in "${apt_packages[@]}"; do
    dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ "${#missing[@]}" -gt 0 ]; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
        echo "setup: installing ${missing[*]}"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
    else
        echo "setup: please install ${missing[*]} (not root, skipping)" >&2
    fi
fi

if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip

# torch alone and first, the CPU build: on Linux x86_64 PyPI resolves the pin
# torch==2.13.0 to the multi-GB CUDA build, which the farm never uses (smplx skins on
# the CPU; Cycles has its own GPU code). In order:
#   1. a CPU build already in .venv: nothing to do;
#   2. `torch==2.13.0+cpu`: the local label names the CPU build, so pip takes it only
#      from where CPU wheels are (a wheelhouse in pip's find-links, a mirror), never
#      PyPI's CUDA build;
#   3. PyTorch's own CPU index (TORCH_INDEX_URL, or a local mirror of it).
# Must match the torch pin in pyproject.toml (tests/test_deploy_faults.py checks it).
TORCH_VERSION=2.13.0
TORCH_INDEX_URL=${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}
cpu_torch() {
    .venv/bin/python -c "import sys, torch; sys.exit(not (torch.__version__.split('+')[0] == '$TORCH_VERSION' and torch.version.cuda is None))" 2>/dev/null
}
if cpu_torch; then
    echo "setup: torch $TORCH_VERSION (CPU) is installed"
elif .venv/bin/python -m pip install -q "torch==$TORCH_VERSION+cpu"; then
    echo "setup: torch $TORCH_VERSION+cpu from a local CPU wheel"
else
    echo "setup: no local CPU wheel of torch $TORCH_VERSION; using $TORCH_INDEX_URL" >&2
    .venv/bin/python -m pip install -q "torch==$TORCH_VERSION" --index-url "$TORCH_INDEX_URL"
fi
cpu_torch || {
    echo "setup: .venv has no CPU build of torch $TORCH_VERSION (a CUDA build would be gigabytes for nothing); uninstall it and run again" >&2
    exit 1
}
.venv/bin/python -m pip install -q -e ".[test]"
echo "setup: ready ($(.venv/bin/python --version))"
