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
# worker, so this image installs every runtime dependency of the project except the
# bpy wheel (read from pyproject.toml by control_requirements.py, so the two images
# cannot drift), on a slim Debian Python 3.11. torch stays (CPU build): the export
# computes SMPL joints with smplx.
ARG PYTHON_IMAGE=python:3.11-slim-bookworm
FROM ${PYTHON_IMAGE}

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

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

RUN pip install --no-cache-dir "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX_URL}"

WORKDIR /opt/blanketgen-farm
COPY pyproject.toml README.md ./
COPY docker/control_requirements.py /tmp/control_requirements.py
RUN python /tmp/control_requirements.py pyproject.toml > /tmp/control-requirements.txt \
    && pip install --no-cache-dir -r /tmp/control-requirements.txt \
    && rm /tmp/control_requirements.py /tmp/control-requirements.txt

COPY farm ./farm
COPY blender_jobs ./blender_jobs
# --no-deps: the dependencies are in place, and bpy is left out on purpose.
RUN pip install --no-cache-dir --no-deps . \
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
