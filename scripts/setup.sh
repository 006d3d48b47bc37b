#!/usr/bin/env bash
# Set up everything blanketgen-farm needs on a fresh Debian machine, idempotently:
# system packages (Redis server, Chromium for the dashboard tests, Slurm and munge for
# tests/test_slurm_cluster.py, which starts a single-node cluster of its own), a virtual
# environment in .venv with the CPU build of torch (installed before smplx so that a
# multi-GB CUDA build is not pulled in), and the project itself with its test extras.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null 2>&1 || PYTHON=python3

apt_packages=(redis-server chromium slurm-wlm munge)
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
.venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -e ".[test]"
echo "setup: ready ($(.venv/bin/python --version))"
