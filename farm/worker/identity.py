"""Who a worker is and what it renders on (from ``farm worker``'s options)."""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass, field
from pathlib import Path

from farm.contract import DeviceSettings, RenderDevice


@dataclass
class WorkerIdentity:
    """Who this worker is and what it renders on (from ``farm worker``'s options)."""

    name: str = field(default_factory=lambda: f"{socket.gethostname()}-{os.getpid()}")
    device: RenderDevice = RenderDevice.CPU
    gpu: int | None = None
    threads: int = 0
    work_root: Path | None = None  # None: the run's own work root under the output
    stages: str = "all"  # which jobs it runs (``farm worker --stages``; farm.broker.queues)
    blender_session: bool = False  # render jobs in one Blender (``--blender-session``)

    def owner(self) -> str:
        """The ledger's owner label for an attempt run by this process."""
        return f"{self.name}:{os.getpid()}"

    def device_settings(self) -> DeviceSettings:
        return DeviceSettings(device=self.device, gpu_index=self.gpu, threads=self.threads)
