"""The Blender side of one job: ``python -m blender_jobs JOB.json``.

The only package that imports ``bpy``, and only in a process started for its job(s);
it copies into Blender the numbers :mod:`farm.scene` worked out (ARCHITECTURE.md,
"The Blender package").
"""
