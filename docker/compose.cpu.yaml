# A box without NVIDIA GPUs: the render workers on the CPU.
#
#   FARM_DEVICE=cpu
#   COMPOSE_FILE=compose.yaml:compose.cpu.yaml      (both in docker/.env)
#
# compose.yaml has every `worker` replica reserve the box's NVIDIA GPUs. Docker refuses
# to start a container with that reservation where the NVIDIA runtime is missing
# ("could not select device driver "nvidia" with capabilities: [[gpu]]"), so on a
# box without GPUs FARM_DEVICE=cpu alone would leave the render workers unstartable.
# This file drops the reservation; everything else about the service stays as
# compose.yaml has it (the entry point claims no GPU with FARM_DEVICE=cpu).
services:
  worker:
    deploy:
      resources:
        reservations:
          devices: !reset []
