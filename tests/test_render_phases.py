"""Cycles' status lines to render phases, and the CPU charged to each
(``blender_jobs/render_phases.py``): plain Python, no Blender. The same recorder in a
real render is checked by ``test_blender_job.py``."""

from __future__ import annotations

import pytest

from blender_jobs.render_phases import PHASES, PhaseClock, phase_of, timing_key
from farm.contract import StageTimings

#: Status lines as Cycles 5.0 printed them for one render (seen with a render_stats
#: handler in Blender 5.0.1 in background mode), with the phase each belongs to.
LINES = [
    ("Mem: 0M | Synchronizing object | Light", "sync"),
    ("Mem: 0M | Initializing", "sync"),
    ("Mem: 0M | Loading render kernels (may take a few minutes the first time)", "sync"),
    ("Mem: 1M | Updating Mesh | Computing attributes", "sync"),
    ("Mem: 1M | Updating Scene BVH | Building BVH 0%", "bvh"),
    ("Mem: 1M | Updating Scene BVH | Copying BVH to device", "bvh"),
    ("Mem: 1M | Updating Lights | Computing tree", "sync"),
    ("Mem: 2M | Sample 0/8", "path_trace"),
    ("Remaining: 00:00.01 | Mem: 2M | Sample 1/8", "path_trace"),
    ("Mem: 2M | Denoising", "denoise"),
    ("Mem: 2M | Finished", "write"),
    ("Time: 00:00.54 (Saving: 00:00.14)", "write"),
]


@pytest.mark.parametrize(("line", "phase"), LINES)
def test_each_status_line_has_its_phase(line: str, phase: str) -> None:
    assert phase_of(line) == phase


def test_the_cpu_between_two_lines_is_charged_to_the_phase_that_ran() -> None:
    now = [0.0]
    clock = PhaseClock(clock=lambda: now[0])
    steps = [  # (CPU seconds since the last line, the next line)
        (0.5, "Mem: 0M | Synchronizing object | Cube"),  # 0.5 s of Python before Cycles
        (1.0, "Mem: 1M | Updating Scene BVH | Building BVH"),  # sync ran 1 s
        (2.0, "Mem: 1M | Updating Lights"),  # the BVH 2 s
        (0.25, "Mem: 2M | Sample 0/16"),  # sync again, 0.25 s
        (8.0, "Mem: 2M | Sample 16/16"),  # path tracing
        (0.0, "Mem: 2M | Denoising"),  # still path tracing: 8 s in all
        (3.0, "Mem: 2M | Finished"),  # denoise 3 s
    ]
    for dt, line in steps:
        now[0] += dt
        clock.report(line)
    now[0] += 0.75  # the PNG written
    got = clock.close()
    assert got == {"sync": 1.25, "bvh": 2.0, "path_trace": 8.0, "denoise": 3.0, "write": 1.25}
    assert sum(got.values()) == pytest.approx(now[0])


def test_every_phase_has_a_field_in_the_results_timings() -> None:
    for phase in PHASES:
        assert timing_key(phase) in StageTimings.model_fields
