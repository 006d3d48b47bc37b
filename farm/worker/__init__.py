"""Celery workers that run jobs through the ledger and promote their output (the
Celery app itself is :mod:`farm.broker.celery_app`).

- :mod:`farm.worker.tasks`        the one task: "run job X"
- :mod:`farm.worker.procedure`    claim, render, heartbeat, promote, complete, follow up
- :mod:`farm.worker.execute`      run Blender on one job, composite, label, write the manifest
- :mod:`farm.worker.runner`       ``farm worker``: the Celery process, reaper, registry
"""
