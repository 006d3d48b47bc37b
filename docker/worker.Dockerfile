# syntax=docker/dockerfile:1
#
# GPU render worker: `farm worker` on one NVIDIA GPU, rendering with Blender's
# Cycles (bpy) through OptiX or CUDA.
#
# Build from the repository root, tagged with the version in pyproject.toml (the tag
# that docker/compose.yaml and deploy/k8s name):
#   docker build -f docker/worker.Dockerfile -t blanketgen-farm/worker:0.1.0 .
#
# The CUDA runtime base brings a CUDA user space that matches the driver the NVIDIA
# Container Toolkit mounts in; Cycles itself loads the driver's libcuda and (for
# OptiX) libnvoptix, which the toolkit injects only with the `graphics` driver
# capability, hence NVIDIA_DRIVER_CAPABILITIES below. The default base needs a host
# driver that supports CUDA 12.4 (R550 or newer); pass another tag with
# --build-arg CUDA_IMAGE=... for older or newer drivers.
ARG CUDA_IMAGE=nvidia/cuda:12.4.1-runtime-ubuntu22.04
FROM ${CUDA_IMAGE}

ARG BPY_VERSION=5.0.1
ARG TORCH_VERSION=2.13.0
# The CPU build of torch: smplx only needs torch for SMPL skinning on the CPU, and
# a bare `torch` requirement would pull a multi-GB CUDA build the worker never uses.
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

ENV DEBIAN_FRONTEND=noninteractive \
    LANG=C.UTF-8 \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

SHELL ["/bin/bash", "-o", "pipefail", "-c"]

# Python 3.11 (the newest CPython that bpy 5.0.1 has a wheel for) from the deadsnakes
# archive, as Ubuntu 22.04 only ships a 3.11 release candidate; the X11/GL client
# libraries that the bpy module links against even when it never opens a window;
# tini as PID 1 so that SIGTERM reaches the worker and zombies are reaped; flock
# (util-linux) for the per-GPU claim in farm-entrypoint.sh.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates gpg-agent software-properties-common \
    && add-apt-repository -y ppa:deadsnakes/ppa \
    && apt-get install -y --no-install-recommends \
        python3.11 python3.11-venv \
        libgl1 libglx0 libegl1 libsm6 libice6 libx11-6 libxext6 libxfixes3 libxi6 \
        libxrender1 libxkbcommon0 libxxf86vm1 \
        tini util-linux \
    && apt-get purge -y --auto-remove software-properties-common gpg-agent \
    && rm -rf /var/lib/apt/lists/*

RUN python3.11 -m venv /opt/venv
ENV VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH

# Installed the way the README's setup installs the project: the CPU build of torch
# first, then bpy (its own layer: 375 MB that rarely changes), then `pip install .`.
RUN pip install --no-cache-dir "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX_URL}"
# hadolint ignore=DL3059
RUN pip install --no-cache-dir "bpy==${BPY_VERSION}"

WORKDIR /opt/blanketgen-farm
COPY pyproject.toml README.md ./
COPY farm ./farm
COPY blender_jobs ./blender_jobs
RUN pip install --no-cache-dir . \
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
ENV NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics \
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
