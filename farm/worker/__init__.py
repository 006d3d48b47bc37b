"""Celery workers that run jobs through the ledger and promote their output (the
Celery app itself is :mod:`farm.broker.celery_app`).

- :mod:`farm.worker.tasks`        the one task: "run job X"
- :mod:`farm.worker.procedure`    claim, render, record: the :class:`JobProcessor` facade
- :mod:`farm.worker.gate`         before a claim: reroute, pause on full disks, quarantine
- :mod:`farm.worker.workspace`    the attempt's folders, spec and cloth track
- :mod:`farm.worker.lease`        the claimed job, heartbeat, SIGTERM, patient ledger writes
- :mod:`farm.worker.finish`       promote, complete, follow up, record failures
- :mod:`farm.worker.execute`      one job on this machine: Blender, then the video
- :mod:`farm.worker.supervise`    one Blender run: work dir, log, kill, result
- :mod:`farm.worker.blender_call` the options of a Blender run, in one object
- :mod:`farm.worker.video_output` composite, label, write the manifest
- :mod:`farm.worker.runner`       ``farm worker``: the Celery process, reaper, registry
"""
