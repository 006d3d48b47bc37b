"""The Celery task: "run job X", handed to this pool process's :class:`JobProcessor`.

The ledger client and the processor are built in the pool process on first use (never
inherited across the fork from Celery's main process), and nothing here imports bpy or
torch: Blender runs in a subprocess per job.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from farm.broker.celery_app import TASK_NAME, JobPublisher, app
from farm.contract import RenderDevice
from farm.scheduler.connection import LedgerConnection
from farm.settings import FarmSettings, WorkerSettings
from farm.worker.procedure import JobProcessor, WorkerIdentity

log = logging.getLogger("farm.worker")

_processor: JobProcessor | None = None
_processor_pid: int | None = None


def processor() -> JobProcessor:
    """This process's job processor (rebuilt after a fork)."""
    global _processor, _processor_pid
    if _processor is None or _processor_pid != os.getpid():
        settings = FarmSettings()
        if not settings.redis_url:
            raise RuntimeError(
                "FARM_REDIS_URL is not set: start workers with `farm worker --redis URL`"
            )
        ws = WorkerSettings()
        ledger = LedgerConnection.for_service(settings.redis_url, settings, "FARM_REDIS_URL").ledger
        identity = WorkerIdentity(
            name=ws.name,
            device=RenderDevice(ws.device),
            gpu=ws.gpu,
            threads=ws.threads,
            work_root=Path(ws.work_root) if ws.work_root else None,
            stages=ws.stages,
            blender_session=ws.blender_session,
        )
        publish = JobPublisher(
            app,
            settings.queue,
            priorities=ledger.broker_priorities,
            routes=ledger.broker_routes,
        )
        _processor = JobProcessor(ledger, publish, identity, settings)
        _processor_pid = os.getpid()
    return _processor


@app.task(name=TASK_NAME, ignore_result=True, acks_late=True, reject_on_worker_lost=True)
def run_job(job_id: str) -> None:
    """Run one job through the ledger (see :mod:`farm.worker.procedure`)."""
    if not isinstance(job_id, str) or not 0 < len(job_id) <= 400:
        log.error("dropping a malformed message: job id %r", job_id)
        return
    outcome = processor().process(job_id)
    log.info("job %s: %s %s", job_id, outcome.outcome, outcome.detail)
