# syntax=docker/dockerfile:1
#
# GPU render worker: `farm worker` on one NVIDIA GPU, rendering with Blender's
# Cycles (bpy) through OptiX or CUDA.
#
# Build from the repository root, tagged with the version in pyproject.toml (the tag
# that docker/compose.yaml and deploy/k8s name):
#   docker build -f docker/worker.Dockerfile -t blanketgen-farm/worker:0.1.0 .
#
# Base: the official Python image (Debian 12 "bookworm"), named by tag for people and
# by digest for the build, so that the same Dockerfile builds on the same bytes
# everywhere. No CUDA base image and no CUDA toolkit: Cycles does not link against the
# CUDA runtime. It loads the driver API (libcuda) at run time and ships its own
# compiled CUDA kernels and OptiX programs inside the bpy wheel; the Blender manual's
# GPU rendering page asks only for a card of compute capability 5.0 or newer and, for
# OptiX, driver 535 or newer (https://docs.blender.org/manual/en/latest/render/cycles/gpu_rendering.html),
# and NVIDIA's OptiX release notes say no CUDA toolkit is needed to run OptiX
# applications (the OptiX symbols come from the driver's libnvoptix). Those driver
# libraries must come from the host anyway, to match its kernel module: the NVIDIA
# Container Toolkit mounts libcuda with the `compute` capability, libnvoptix and
# libnvidia-rtcore with `graphics`, and nvidia-smi with `utility` (libnvidia-container's
# list of libraries per capability), hence NVIDIA_DRIVER_CAPABILITIES below. The host
# driver must be R535 or newer for OptiX. torch is the CPU build and needs no CUDA.
#
# The digest is that of the multi-arch image index Docker Hub served for
# python:3.11.9-slim-bookworm (Python 3.11.9, built 10 April 2024), as Renovate and
# `docker pull` logs recorded it in public repositories. Override the base with
# --build-arg PYTHON_IMAGE=python:<tag>@sha256:<digest>; a new
# digest is read with `docker buildx imagetools inspect python:<tag>`. It must stay a
# CPython 3.11 on glibc >= 2.28: the lock (docker/requirements/worker.lock.txt) is
# resolved for cp311 manylinux_2_28 x86_64 wheels.
ARG PYTHON_IMAGE=python:3.11.9-slim-bookworm@sha256:dad770592ab3582ab2dabcf0e18a863df9d86bd9d23efcfa614110ce49ac20e4
FROM ${PYTHON_IMAGE}

ENV DEBIAN_FRONTEND=noninteractive \
    LANG=C.UTF-8 \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

SHELL ["/bin/bash", "-o", "pipefail", "-c"]

# Python 3.11 (the newest CPython that bpy 5.0.1 has a wheel for) is the base image's;
# no PPA and no third-party apt repository. From Debian: the X11/GL client libraries
# that the bpy module links against even when it never opens a window (the list that
# deploy/slurm/install.sh and its README name); tini as PID 1 so that SIGTERM reaches
# the worker and zombies are reaped; flock (util-linux) for the per-GPU claim in
# farm-entrypoint.sh. Debian's versions are not pinned (DL3008): the digest fixes the
# base, and bookworm's security updates are wanted.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        libgl1 libglx0 libegl1 libsm6 libice6 libx11-6 libxext6 libxfixes3 libxi6 \
        libxrender1 libxkbcommon0 libxxf86vm1 \
        tini util-linux \
    && rm -rf /var/lib/apt/lists/*

RUN python -m venv /opt/venv
ENV VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH

# Every dependency from the lock (docker/requirements/worker.lock.txt, made from
# pyproject.toml by docker/lock_requirements.py): exact versions, each file checked
# against its sha256, --no-deps so that pip resolves nothing of its own and
# --only-binary so that it builds nothing. torch is the CPU build (smplx only needs it
# for SMPL skinning on the CPU; PyPI's Linux torch is a multi-GB CUDA build), pinned
# by its URL on PyTorch's CPU index; bpy is pyproject.toml's bpy==5.0.1.
COPY docker/requirements/worker.lock.txt /tmp/worker.lock.txt
RUN pip install --no-cache-dir --require-hashes --no-deps --only-binary=:all: \
        -r /tmp/worker.lock.txt \
    && rm /tmp/worker.lock.txt

# The project itself, with the lock's setuptools (--no-build-isolation: no unlocked
# build requirements are fetched) and without dependencies (all in place).
WORKDIR /opt/blanketgen-farm
COPY pyproject.toml README.md ./
COPY farm ./farm
COPY blender_jobs ./blender_jobs
RUN pip install --no-cache-dir --no-deps --no-build-isolation . \
    && pip check \
    && python -c "import farm.cli"

COPY --chmod=0755 docker/farm-entrypoint.sh /usr/local/bin/farm-entrypoint.sh
COPY --chmod=0755 docker/farm-healthcheck.sh /usr/local/bin/farm-healthcheck.sh

# An unprivileged user. Its uid (1000) must be able to write the output root: chown
# the host directory, or run the container with `user:` set to the owner's uid.
RUN useradd --create-home --uid 1000 --user-group farm \
    && mkdir -p /var/lock/farm-gpu \
    && chown farm:farm /var/lock/farm-gpu

# Worker settings (see the README's deployment section):
#   FARM_DEVICE   optix | cuda | cpu     Cycles device type.
#   FARM_GPU      N | auto              GPU index inside the container; `auto` claims a
#                                       free GPU of the host (compose --scale).
#   FARM_HEARTBEAT_FILE                 touched by the worker at each heartbeat; the
#                                       health check and liveness probe read its age.
#   FARM_WORK_DIR (/tmp/farm-work)      Blender's per-job work files (`--work-dir`).
# CUDA_DEVICE_ORDER makes CUDA's device numbers those of nvidia-smi.
# NVIDIA_VISIBLE_DEVICES=all as NVIDIA's CUDA images set it (compose's --gpus and
# Kubernetes' device plugin narrow it; the simulation workers set it to void).
ENV NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics \
    CUDA_DEVICE_ORDER=PCI_BUS_ID \
    FARM_DEVICE=optix \
    FARM_GPU=0 \
    FARM_HEARTBEAT_FILE=/tmp/farm-heartbeat

# Numeric, so that Kubernetes' runAsNonRoot can verify it.
USER 1000:1000
WORKDIR /home/farm

HEALTHCHECK --interval=30s --timeout=5s --start-period=120s --retries=3 \
    CMD ["/usr/local/bin/farm-healthcheck.sh"]

ENTRYPOINT ["/usr/bin/tini", "--", "/usr/local/bin/farm-entrypoint.sh"]
CMD ["worker"]
