"""A varied blanket wider than its bed, in real Blender, on the sample's patient in bed:
it hangs over the bed's side and lies on the floor past it, rather than lying flat on
air past the mattress (the fixed presets' 3 m bed) or hanging through the floor."""

from __future__ import annotations

import numpy as np
import pytest

from farm.contract import JobStage
from farm.scene import blanket_draw as bd
from farm.scene.cloth_track import read_track
from farm.scene.job_inputs import prepare_job_inputs
from farm.scene.scene_plan import build_scene_plan
from farm.storage.layout import staging_dir
from farm.worker.blender_call import BlenderCall
from farm.worker.execute import execute_job
from tests.bed_jobs import BED_CLOTH, varied_bed_spec

pytestmark = pytest.mark.blender

#: A seed whose draw is a 2.17 m blanket 0.36 m off the middle of a 1.04 m bed
#: 0.53 m high, hardly rotated, no arm on top: it overhangs one side by about 0.9 m
#: (checked below from the pure draw, before Blender runs).
SEED = 261
#: How far (m) a resting cloth vertex may sit inside a collider's surface (Blender's
#: collision distance and the cloth's thickness).
SKIN_M = 0.03
#: How far past the bed's side the cloth may still be bending over its edge (m).
RIM_M = 0.15


def test_a_blanket_wider_than_its_bed_hangs_over_the_side_onto_the_floor(
    bed_sample, tmp_path_factory
) -> None:
    root = tmp_path_factory.mktemp("drape")
    cloth = BED_CLOTH.model_copy(update={"settle_frames": 40})
    spec = varied_bed_spec(bed_sample, SEED, root / "work", cloth=cloth, frame_limit=1)
    planned = bd.draw_blanket(SEED, spec.scene.blanket, cloth, (0.67, 1.74))
    assert planned.bed_size_m is not None and planned.bed_height_m is not None
    overhang = planned.placement.width_m / 2 + abs(planned.offset_m) - planned.bed_size_m[0] / 2
    assert overhang > planned.bed_height_m + 0.2 and not planned.limbs_over
    sim = spec.for_stage(JobStage.SIMULATE, root / "track.npz")
    result = execute_job(sim, staging_dir(root, spec.video_name, "t"), BlenderCall())
    assert result.ok, result.message
    track, _ = read_track(root / "track.npz")
    assert track.blanket_draw is not None and track.bed_axes is not None
    plan = build_scene_plan(
        spec, prepare_job_inputs(spec), bed_axes=track.bed_axes, blanket_draw=track.blanket_draw
    )
    assert plan.floor_matrix is not None and plan.floor_size_m is not None
    w, length, h = plan.bed_size_m
    # The blanket at the first frame in the bed's frame: x across, y along, z up out of
    # its top.
    M = plan.bed_matrix
    local = (np.asarray(track.vertices[0], np.float64) - M[:3, 3]) @ M[:3, :3]
    x, y, z = local.T
    top, bottom = h / 2, -h / 2
    beyond = (np.abs(x) > w / 2 + SKIN_M) & (np.abs(y) < length / 2)  # past a side
    on_bed = (np.abs(x) < w / 2 - SKIN_M) & (np.abs(y) < length / 2 - SKIN_M)
    assert beyond.mean() > 0.2, "the blanket does not reach past the bed's side"
    # Past the rim, where the cloth bends over the edge, nothing lies flat at the
    # bed's top: it hangs down ...
    past_rim = (np.abs(x) > w / 2 + RIM_M) & (np.abs(y) < length / 2)
    assert past_rim.sum() > 20
    assert (z[past_rim] < top - 0.1).mean() > 0.95, np.percentile(z[past_rim], [5, 50, 95])
    # ... down to the floor, and not through it.
    assert (z[beyond] < bottom + 0.1).sum() > 10, np.percentile(z[beyond], [5, 50, 95])
    assert z.min() > bottom - SKIN_M, z.min()
    # On the bed, the blanket is on the body or the mattress, not inside it.
    assert on_bed.any() and (z[on_bed] > top - SKIN_M).all(), z[on_bed].min()
