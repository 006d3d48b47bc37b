"""``python bench/bench_body.py INPUTS.npz DRIVER N``: cost of driving the body.

Builds only the body (no cloth, no render) for an N-frame track (the inputs' frames
repeated) with the given driver (``mesh_cache`` or ``shape_keys``), evaluates it at
up to 50 frames across the track and prints one JSON line: build seconds, evaluation
milliseconds per frame, peak memory. Run by ``bench/bench_frame_times.py`` in its own
process, since bpy is imported only under ``blender_jobs`` (this script uses it only
through ``blender_jobs.body`` and ``blender_jobs.scene``).
"""

from __future__ import annotations

import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from blender_jobs import body, scene
from farm.scene.job_inputs import JobInputs


def main(argv: list[str]) -> None:
    inputs = JobInputs.load(Path(argv[1]))
    driver, n = argv[2], int(argv[3])
    reps = n // inputs.n_frames + 1
    track = np.concatenate([inputs.vertices] * reps)[:n]
    timeline = body.body_timeline(track, 24)
    sc = scene.new_empty_scene()
    cols = scene.make_collections(sc)
    scene.set_timeline(sc, len(timeline))
    with tempfile.TemporaryDirectory() as work:
        t0 = time.perf_counter()
        obj = body.add_body(cols[scene.BODY], timeline, inputs.faces, Path(work), driver=driver)
        build = time.perf_counter() - t0
        frames = range(1, len(timeline) + 1, max(1, len(timeline) // 50))
        t0 = time.perf_counter()
        for f in frames:
            sc.frame_set(f)
            _ = scene.evaluated_mesh(obj).vertices[0].co
        per_frame = (time.perf_counter() - t0) / len(frames)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"driver": driver, "frames": n, "build_s": build,
                      "eval_ms": per_frame * 1000, "peak_mb": peak_mb}))  # fmt: skip


if __name__ == "__main__":
    main(sys.argv)
