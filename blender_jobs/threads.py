"""How many threads a Blender job process may start: ``farm worker --threads N``.

``scene.render.threads`` caps Cycles' render threads only. The cloth solver, the
depsgraph and Blender's other parallel loops run on Blender's task scheduler (TBB),
which sizes itself once, when ``bpy`` is imported, from the CPUs the process may run
on (its affinity mask); numpy's BLAS and torch (the SMPL skinning of the job's inputs)
size their pools from ``OMP_NUM_THREADS`` & co. So a worker given ``--threads N``
exports ``BLANKETGEN_THREADS=N`` with those variables to its job processes
(:func:`farm.contract.thread_cap_env`), and here ``bpy`` is imported with the affinity
narrowed to N CPUs, then widened again: Blender and TBB count N and keep that count,
while the N threads still run on any of the process's CPUs (no pinning to the first
cores, which would pile the workers of one box onto the same ones).

No ``bpy`` at the top: this module is imported before it.
"""

from __future__ import annotations

import os
import sys

from farm.contract import THREADS_ENV


def thread_cap() -> int:
    """The cap the worker set (``BLANKETGEN_THREADS``), or 0: no cap."""
    raw = os.environ.get(THREADS_ENV, "").strip()
    if not raw:
        return 0
    if not raw.isdigit():
        raise ValueError(f"{THREADS_ENV} must be a whole number of threads, got {raw!r}")
    return int(raw)


def import_bpy() -> None:
    """Import ``bpy`` once, under the thread cap; a no-op once it is imported (a
    Blender session imports it at its start, for all its jobs)."""
    if "bpy" in sys.modules:
        return
    cap = thread_cap()
    allowed = os.sched_getaffinity(0)
    if cap <= 0 or cap >= len(allowed):
        import bpy  # noqa: F401

        return
    os.sched_setaffinity(0, set(sorted(allowed)[:cap]))
    try:
        import bpy  # noqa: F401
    finally:
        os.sched_setaffinity(0, allowed)
