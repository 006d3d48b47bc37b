"""blanketgen-farm: BlanketGen's blanket augmentation of 3DPW as a distributed render farm.

Stages, each in its own package, bottom layer first (ARCHITECTURE.md draws the flow;
``tests/test_layers.py`` keeps every import pointing down):

- ``farm.contract``, ``farm.errors``, ``farm.settings``, ``farm.util``  the core
- ``farm.dataset``     read and validate 3DPW sequences and SMPL models
- ``farm.sample``      generate a small dataset in the exact 3DPW / SMPL formats
- ``farm.scene``      the render stage without bpy: job inputs, geometry, compositing
- ``farm.storage``     output roots, the video layout and manifest, every derived path
- ``farm.broker``      Redis URLs, the embedded Redis, the Celery app and publishing
- ``farm.labels``      per-frame ground truth and occlusion labels (worker and export)
- ``blender_jobs``     the only place bpy is imported: scene, cloth, Cycles render
- ``farm.scheduler``   plan runs into jobs; the Redis ledger and its connection
- ``farm.worker``      Celery workers that run jobs and promote their output
- ``farm.local``       the one-machine run (embedded Redis, local workers)
- ``farm.export``, ``farm.evaluate``  HybrIK-ready dataset, then PA-MPJPE
- ``farm.operator``, ``farm.dashboard``, ``farm.cli``  what operators use
"""

__version__ = "0.1.0"
