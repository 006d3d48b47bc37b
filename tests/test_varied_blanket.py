"""The varied blanket in real Blender: a job of the ``varied`` preset runs, and its
``meta.json`` records what the seed drew (the draw the pure function gives again) and
whether the cloth came to rest before the settle cap."""

from __future__ import annotations

import pytest

from farm.contract import FABRICS, SceneSettings
from farm.scene import blanket_draw as bd
from farm.storage.layout import read_manifest
from tests.test_blender_job import TEST_CLOTH, make_spec, run_job

pytestmark = pytest.mark.blender


def test_varied_preset_runs_and_records_its_draw(sample_root, tmp_path_factory) -> None:
    out = tmp_path_factory.mktemp("varied")
    scene = SceneSettings(blanket=SceneSettings.preset("varied").blanket, cloth=TEST_CLOTH)
    run = run_job(make_spec(sample_root, out, frames=3, scene=scene), out)
    assert run.result.ok, run.result.message
    assert run.video is not None
    meta = read_manifest(run.video)
    draw = meta.result.blanket_draw
    assert draw is not None and draw.fabric in FABRICS
    # The draw is the seed's: the pure function gives it again from the recorded extent.
    spec = meta.spec
    again = bd.draw_blanket(
        spec.seed,
        spec.scene.blanket,
        spec.scene.cloth,
        draw.body_extent_m,
        behind=draw.limbs_behind,
        reach_m=draw.body_reach_m,
    )
    assert again == draw
    p = draw.placement
    for key, value in (("width_m", p.width_m), ("rotation_deg", p.rotation_deg)):
        assert bd.RANGES[key][0] <= value <= bd.RANGES[key][1]
    assert bd.RANGES["drop_m"][0] <= p.start_distance_m <= bd.RANGES["drop_m"][1]
    # Settling is reported: the residual and whether the cap ended it.
    r = meta.result
    assert r.settle_residual_m_s is not None and isinstance(r.settle_at_rest, bool)
    assert r.settle_at_rest == (r.settle_residual_m_s < TEST_CLOTH.rest_speed_m_s)
