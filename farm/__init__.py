"""blanketgen-farm: BlanketGen's blanket augmentation of 3DPW as a distributed render farm.

Stages, each in its own place:

- ``farm.dataset``        read and validate 3DPW sequences and SMPL models
- ``farm.sample``         generate a small dataset in the exact 3DPW / SMPL formats
- ``farm.render.job_inputs``     turn one job spec into per-frame body meshes and cameras
- ``farm.render.geometry``       camera, bed, blanket placement and distance checks (numpy)
- ``blender_jobs``        the only place bpy is imported: scene, cloth, Cycles render
- ``farm.render.compositing``    alpha-over of the rendered blanket onto the source frames
- ``farm.scheduler``      plan runs into jobs; the Redis ledger
- ``farm.worker``         Celery workers that run jobs and promote their output
- ``farm.export``, ``farm.evaluate``  HybrIK-ready dataset and PA-MPJPE
"""

__version__ = "0.1.0"
