# syntax=docker/dockerfile:1
#
# Control image: the scheduler (`farm submit`), the operator CLI (`farm status`,
# `farm requeue`, `farm export`, ...) and the web dashboard (`farm dashboard`).
#
# Build from the repository root, tagged with the version in pyproject.toml (the tag
# that docker/compose.yaml and deploy/k8s name):
#   docker build -f docker/control.Dockerfile -t blanketgen-farm/control:0.1.0 .
#
# No GPU and no Blender: bpy is imported only in the per-job Blender process of a
# worker, so this image installs docker/requirements/control.lock.txt, which is the
# worker's lock without bpy and the packages only bpy needs (both locks are made from
# pyproject.toml by docker/lock_requirements.py, the control one with the worker's
# versions as constraints, so the two images cannot drift). torch stays (CPU build):
# the export computes SMPL joints with smplx. That also means this image is not
# several times smaller than the worker, only about 1 GB: torch (about 750 MB
# installed), scipy, OpenCV, sympy and numpy (about 450 MB) are in both; the worker
# adds bpy (about 820 MB installed) and the X11/GL client libraries (about 200 MB with
# the Mesa drivers and LLVM that Debian's libgl1/libegl1 pull in).
#
# The same base as the worker image, pinned by digest (see worker.Dockerfile for how
# to override it and where the digest comes from).
ARG PYTHON_IMAGE=python:3.11.9-slim-bookworm@sha256:dad770592ab3582ab2dabcf0e18a863df9d86bd9d23efcfa614110ce49ac20e4
FROM ${PYTHON_IMAGE}

ENV LANG=C.UTF-8 \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

SHELL ["/bin/bash", "-o", "pipefail", "-c"]

# tini as PID 1 (signals, zombies); redis-tools for an operator's redis-cli.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends tini redis-tools \
    && rm -rf /var/lib/apt/lists/*

RUN python -m venv /opt/venv
ENV VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH

# Every dependency from the lock: exact versions, sha256-checked, nothing resolved or
# built by pip at build time (see worker.Dockerfile).
COPY docker/requirements/control.lock.txt /tmp/control.lock.txt
RUN pip install --no-cache-dir --require-hashes --no-deps --only-binary=:all: \
        -r /tmp/control.lock.txt \
    && rm /tmp/control.lock.txt

WORKDIR /opt/blanketgen-farm
COPY pyproject.toml README.md ./
COPY farm ./farm
COPY blender_jobs ./blender_jobs
# --no-deps: the dependencies are in place, and bpy is left out on purpose (so no
# `pip check` here: it would report the missing bpy).
RUN pip install --no-cache-dir --no-deps --no-build-isolation . \
    && python -c "import farm.cli"

COPY --chmod=0755 docker/farm-entrypoint.sh /usr/local/bin/farm-entrypoint.sh

RUN useradd --create-home --uid 1000 --user-group farm
USER 1000:1000
WORKDIR /home/farm

# The dashboard's port inside the container (published by compose / a Service).
ENV FARM_DASHBOARD_HOST=0.0.0.0 \
    FARM_DASHBOARD_PORT=8080
EXPOSE 8080

ENTRYPOINT ["/usr/bin/tini", "--", "/usr/local/bin/farm-entrypoint.sh"]
CMD ["dashboard"]
