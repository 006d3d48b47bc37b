"""Where a frame's render CPU goes: Cycles' phases, from its own progress reports.

Cycles reports each step of a render as a status line (``Synchronizing object``,
``Updating Scene BVH | Building BVH``, ``Sample 3/16``, ``Denoising``, ``Finished``),
which Blender hands to the ``render_stats`` handlers, in background mode too. The
recorder notes the process's CPU time (every thread: Cycles renders on its own) at
each change of phase and charges the CPU since the last change to the phase that ran
it, so ``render_cpu_s`` splits into

- ``sync``: Blender's scene to Cycles' (objects, meshes, shaders, lights, images) and
  the kernels' set-up;
- ``bvh``: building the ray-tracing acceleration structure;
- ``path_trace``: the samples, and the denoiser: Cycles 5.0 reports no line of its
  own for OpenImageDenoise, which runs within the last sample's update (measured: a
  640 x 640 frame at 16 samples, 1.4 CPU-s without denoising, 5.3 with, all of it
  between ``Sample`` lines and ``Finished``);
- ``denoise``: what Cycles does report as denoising (loading its kernels);
- ``write``: from the ``Finished`` line to the next render (the PNG written, the
  layer's result freed) and the Python around the render calls (the crop box, the
  camera pose).

``bench/bench_throughput.py`` prints the split per profile. Which line means which
phase is :func:`phase_of`, plain Python so that it is tested without Blender.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, MutableMapping
from contextlib import contextmanager

#: The phases, in the order a render goes through them.
PHASES = ("sync", "bvh", "path_trace", "denoise", "write")


def phase_of(stats: str) -> str:
    """The phase of one of Cycles' status lines (the text after the memory figure)."""
    text = stats.lower()
    if "finished" in text or "saving" in text:
        return "write"
    if "denois" in text:
        return "denoise"
    if "sample" in text or "path tracing" in text or "rendered" in text:
        return "path_trace"
    if "bvh" in text:
        return "bvh"
    return "sync"


def timing_key(phase: str) -> str:
    """The phase's entry in a job's timings."""
    return f"render_{phase}_cpu_s"


class PhaseClock:
    """CPU seconds per phase, charged at each change of phase (the module doc)."""

    def __init__(self, clock: Callable[[], float] = time.process_time) -> None:
        self.clock = clock
        self.cpu = dict.fromkeys(PHASES, 0.0)
        self.phase = "write"  # before Cycles' first line: the Python around the render
        self.since = clock()

    def report(self, stats: str) -> None:
        """One of Cycles' status lines."""
        phase = phase_of(stats)
        if phase != self.phase:
            self._charge()
            self.phase = phase

    def close(self) -> dict[str, float]:
        """The CPU seconds per phase, up to now."""
        self._charge()
        return dict(self.cpu)

    def _charge(self) -> None:
        now = self.clock()
        self.cpu[self.phase] += now - self.since
        self.since = now


@contextmanager
def recorded_phases(timings: MutableMapping[str, float]) -> Iterator[PhaseClock]:
    """Charge the renders inside the block to ``timings``' per-phase entries
    (:func:`timing_key`), added to what they held."""
    import bpy  # noqa: PLC0415 - Blender's module: only inside Blender's process

    clock = PhaseClock()

    def handler(stats: str) -> None:
        clock.report(stats)

    bpy.app.handlers.render_stats.append(handler)
    try:
        yield clock
    finally:
        bpy.app.handlers.render_stats.remove(handler)
        for phase, cpu in clock.close().items():
            key = timing_key(phase)
            timings[key] = timings.get(key, 0.0) + cpu
