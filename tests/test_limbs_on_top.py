"""An arm on top of the blanket, in real Blender, on the sample's patient in bed: the
varied draw that leaves the left arm on top holds it up while the blanket drapes and
lays it down onto it, so the arm shows in front of the blanket and its joints are
labelled visible, while the right arm, under the same blanket, is hidden; the blanket
comes to rest after the arm is down."""

from __future__ import annotations

import numpy as np
import pytest

from farm.contract import Diagnostics
from farm.labels.labels_file import read_labels
from farm.scene import blanket_draw as bd
from farm.scene.body_parts import DOWN_BY_FRAME, SETTLE_AFTER_DOWN
from farm.storage.layout import read_manifest
from tests.bed_jobs import varied_bed_spec
from tests.test_blender_job import run_job

pytestmark = pytest.mark.blender

#: A seed whose draw is a wide blanket up to the chest, hardly rotated or offset, with
#: the left arm on top (checked below from the pure draw, before Blender runs).
SEED = 760
ARMS = {"left": (16, 18, 20, 22), "right": (17, 19, 21, 23)}  # shoulder .. hand


def test_an_arm_on_top_of_the_blanket_shows_and_is_labelled_visible(
    bed_sample, tmp_path_factory
) -> None:
    root = tmp_path_factory.mktemp("limbs")
    spec = varied_bed_spec(
        bed_sample,
        SEED,
        root / "work",
        frame_limit=3,
        diagnostics=Diagnostics(body_silhouette=True),
    )
    planned = bd.draw_blanket(SEED, spec.scene.blanket, spec.scene.cloth, (0.67, 1.74))
    assert planned.limbs_over == ("left_arm",) and planned.upper_edge > 0.75
    run = run_job(spec, root)
    assert run.result.ok, run.result.message
    assert run.video is not None
    meta = read_manifest(run.video)
    draw = meta.result.blanket_draw
    assert draw is not None and draw.limbs_over == ("left_arm",)
    # The blanket settled from when the arm was down, and came to rest.
    assert meta.result.settle_frames >= DOWN_BY_FRAME + SETTLE_AFTER_DOWN
    assert meta.result.settle_at_rest, meta.result.settle_residual_m_s
    labels = read_labels(run.video)
    assert labels is not None
    subject = labels.subject(0)
    assert subject is not None
    occ = np.asarray(subject.smpl_occluded, dtype=bool)
    # The arm on top is seen in every frame, shoulder to hand; the one under the
    # blanket is hidden from the elbow on; the blanket still hides the hips and legs.
    assert not occ[:, ARMS["left"]].any(), occ[:, 16:24]
    assert occ[:, ARMS["right"][1:]].all(), occ[:, 16:24]
    assert occ[:, [0, 1, 2, 4, 5]].all()
