"""Celery workers that run jobs through the ledger and promote their output.

- :mod:`farm.broker.celery_app`   the Celery app (JSON only, late acks, prefetch 1)
- :mod:`farm.worker.tasks`        the one task: "run job X"
- :mod:`farm.worker.procedure`  claim, render, heartbeat, promote, complete, follow up
- :mod:`farm.worker.runner`       ``farm worker``: the Celery process, reaper, registry
"""
