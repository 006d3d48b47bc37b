"""Jobs of the ``varied`` blanket on the sample's patient in bed (``ward_bed_00``), for
the real-Blender tests of what lies on or around the bed (arms on top, the bed's
edges): one spec builder over the shared bed sample (``bed_sample`` in conftest)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from farm.contract import ClothSettings, JobSpec, SceneSettings
from tests.test_blender_job import TEST_CLOTH, TEST_PROFILE

BED = "ward_bed_00"
#: The bed tests' cloth: a small grid, and room to settle after an arm is laid down.
BED_CLOTH: ClothSettings = TEST_CLOTH.model_copy(
    update={"grid": 24, "settle_frames": 24, "settle_max_frames": 72}
)


def varied_bed_spec(
    info: Any, seed: int, out: Path, *, cloth: ClothSettings = BED_CLOTH, **kw: Any
) -> JobSpec:
    """The job of subject 0 of :data:`BED` from frame 0, with the varied blanket the
    ``seed`` draws (``kw``: more JobSpec fields, e.g. ``frame_limit``)."""
    scene = SceneSettings(blanket=SceneSettings.preset("varied").blanket, cloth=cloth)
    return JobSpec(
        dataset_root=info.dataset_root,
        smpl_dir=info.smpl_dir,
        split=info.sequence(BED).split,
        sequence=BED,
        subject=0,
        start_frame=0,
        seed=seed,
        profile=TEST_PROFILE,
        scene=scene,
        output_dir=out,
        **kw,
    )
