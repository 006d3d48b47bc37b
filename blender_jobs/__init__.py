"""The Blender side of one job: ``python -m blender_jobs JOB.json``.

This package is the only place in the project that imports ``bpy``, and it is only
imported in a process started for one job (Blender's memory grows when one process
renders many scenes, and a crash or a timeout must not take a worker with it).

- :mod:`blender_jobs.scene`   empty scene, collections and view layers, camera, sun
- :mod:`blender_jobs.body`    the subject's animated mesh (PC2 + Mesh Cache) and the bed
- :mod:`blender_jobs.cloth`   the blanket plane, its cloth settings and material
- :mod:`blender_jobs.render`  Cycles settings, device choice, per-layer renders
- :mod:`blender_jobs.job`     applies the scene plan: build the scene, settle, render frames
- :mod:`blender_jobs.tally`   what a running job has done, its progress lines, its stops
- :mod:`blender_jobs.track_stage`  writes a simulation's cloth track, checks a render's
- :mod:`blender_jobs.disk`    tells a disk's failure from the job's
- :mod:`blender_jobs.job_file`  reads the spec, writes ``result.json`` whatever happens
- :mod:`blender_jobs.session`  ``--serve``: many jobs in one Blender, one after another
- :mod:`blender_jobs.__main__`  the command line of the two

The numbers (camera, placement, checks) come from :mod:`farm.scene.geometry`, gathered for
one job by :func:`farm.scene.scene_plan.build_scene_plan`; this package only copies them
into Blender.
"""
