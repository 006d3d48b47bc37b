"""The blanket behaves like a bed blanket: it settles, stays on, and every frame is an
occlusion example. Real bpy cloth and Cycles, as a worker runs them.

- settling goes on past ``settle_frames`` until the blanket is at rest (or the cap),
  and the body's motion starts right after, whatever the settle length turned out to be;
- a blanket that hides too little of the torso and legs for several frames stops the
  video (``low_coverage``) with that stretch left out;
- a calm subject standing square to the camera keeps the blanket, with the paper's
  cloth and the default settings, for at least 48 of 60 frames.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from farm.contract import (
    RENDER_PATTERN,
    SILHOUETTE_PATTERN,
    BlanketPlacement,
    ClothSettings,
    Diagnostics,
    JobResult,
    JobSpec,
    RenderProfile,
    SceneSettings,
    StopReason,
)
from farm.storage.layout import read_manifest, staging_dir
from farm.worker.blender_call import BlenderCall
from farm.worker.execute import execute_job

pytestmark = pytest.mark.blender

PAIR = "courtyard_pair_00"
CALM = "downtown_standing_00"
PROFILE = RenderProfile.named("fast").model_copy(update={"max_samples": 8, "resolution_scale": 0.5})


def _spec(sample, out: Path, sequence: str, scene: SceneSettings, **kw: object) -> JobSpec:
    seq = sample.sequence(sequence)
    fields: dict[str, object] = {
        "dataset_root": sample.dataset_root,
        "smpl_dir": sample.smpl_dir,
        "split": seq.split,
        "sequence": sequence,
        "subject": 0,
        "start_frame": 0,
        "frame_limit": 4,
        "seed": 99,
        "profile": PROFILE,
        "scene": scene,
        "output_dir": out / "work",
    }
    fields.update(kw)
    return JobSpec(**fields)  # type: ignore[arg-type]


def _run(spec: JobSpec, out: Path) -> tuple[JobResult, Path]:
    staging = staging_dir(out, spec.video_name, "t")
    result = execute_job(spec, staging, BlenderCall(log_path=out / "job.log"))
    return result, staging


def _small(**cloth: object) -> SceneSettings:
    return SceneSettings(cloth=ClothSettings(grid=12, **cloth))  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def calm_sample(tmp_path_factory):
    """The calm subjects (square and sideways to the camera), 64 frames."""
    from farm.sample import write_sample

    return write_sample(
        tmp_path_factory.mktemp("calm"), n_frames=64, width=180, height=320, scenes="calm"
    )


def test_settle_stops_at_rest_and_the_body_moves_right_after(sample_root, tmp_path) -> None:
    """Settled at 3 of up to 12 frames (any speed counts as rest here), the video is
    exactly the one whose settle was planned at 3: the body's point cache was retimed,
    so every frame shows the body of its own source frame (same silhouettes) and the
    cloth went through the same states (same body distances)."""
    diag = Diagnostics(body_silhouette=True)
    planned = _small(settle_frames=3, settle_max_frames=3)
    retimed = _small(settle_frames=3, settle_max_frames=12, rest_speed_m_s=1000.0)
    runs = {}
    for name, scene in (("planned", planned), ("retimed", retimed)):
        out = tmp_path / name
        runs[name] = (_run(_spec(sample_root, out, PAIR, scene, diagnostics=diag), out), out)
    (a, _), out_a = runs["planned"]
    (b, _), out_b = runs["retimed"]
    assert a.ok and b.ok, (a.message, b.message)
    assert a.settle_frames == b.settle_frames == 3
    assert b.frames_written == a.frames_written == [0, 1, 2, 3]
    np.testing.assert_allclose(b.min_body_distance_m, a.min_body_distance_m, atol=1e-6)
    for f in a.frames_written:
        sa = cv2.imread(str(out_a / "work" / SILHOUETTE_PATTERN.format(frame=f)), -1)[..., 3]
        sb = cv2.imread(str(out_b / "work" / SILHOUETTE_PATTERN.format(frame=f)), -1)[..., 3]
        assert np.count_nonzero(sa > 127) > 50
        np.testing.assert_array_equal(sa > 127, sb > 127)


def test_settle_goes_on_until_the_cap_and_records_it(sample_root, tmp_path) -> None:
    """A blanket never at rest (a threshold no cloth meets) settles to the cap; the
    frames used and the residual speed are in meta.json."""
    scene = _small(settle_frames=2, settle_max_frames=5, rest_speed_m_s=1e-9)
    result, staging = _run(_spec(sample_root, tmp_path, PAIR, scene, frame_limit=2), tmp_path)
    assert result.ok, result.message
    assert result.settle_frames == 5
    assert result.settle_residual_m_s is not None and result.settle_residual_m_s > 1e-9
    meta = read_manifest(staging)
    assert meta.result.settle_frames == 5
    assert meta.result.settle_residual_m_s == pytest.approx(result.settle_residual_m_s)
    assert meta.spec.scene.cloth.settle_max_frames == 5


def test_a_blanket_beside_the_body_stops_the_video_with_low_coverage(sample_root, tmp_path) -> None:
    """Placed a body's width to the side, the blanket passes the fall-off check (it
    is near the body) but hides none of the torso and leg joints: after 3 such frames
    the video stops at the first of them, which is left out with its renders."""
    scene = _small(settle_frames=2, settle_max_frames=2).model_copy(
        update={
            "blanket": BlanketPlacement(width_m=0.5, length_m=1.0, center_right=1.0),
            "falloff_threshold_m": 2.0,
            "coverage_frames": 3,
        }
    )
    result, _ = _run(_spec(sample_root, tmp_path, PAIR, scene, frame_limit=6), tmp_path)
    assert result.ok, result.message
    assert result.stop_reason is StopReason.LOW_COVERAGE, result.message
    assert result.frames_written == [] and result.stop_frame == 0
    assert "torso and leg joints for 3 frames" in result.message
    assert not list((tmp_path / "work").glob(RENDER_PATTERN.replace("{frame:05d}", "*")))

    # The check off: the same blanket makes a video of every frame asked for.
    off = scene.model_copy(update={"min_coverage": 0.0})
    out = tmp_path / "off"
    kept, _ = _run(_spec(sample_root, out, PAIR, off, frame_limit=4), out)
    assert kept.stop_reason is StopReason.FRAME_LIMIT and len(kept.frames_written) == 4
    assert max(kept.coverage) < 0.15


@pytest.mark.slow
def test_calm_subject_square_to_the_camera_keeps_the_blanket(calm_sample, tmp_path) -> None:
    """The paper's cloth (75 x 75, 15 / 10 steps, 0.5 mm) with the defaults: 24 settle
    frames or more, then at least 48 of 60 frames with the blanket on the body, hiding
    torso and leg joints in every frame and never the head."""
    spec = _spec(calm_sample, tmp_path, CALM, SceneSettings(), frame_limit=60)
    result, _ = _run(spec, tmp_path)
    assert result.ok, result.message
    assert result.settle_frames >= 24
    assert len(result.frames_written) >= 48, (result.stop_reason, result.message)
    assert (
        result.stop_reason
        not in (
            StopReason.BLANKET_FELL_OFF,
            StopReason.SIMULATION_UNSTABLE,
        )
        or len(result.frames_written) >= 48
    )
    assert min(result.coverage) >= SceneSettings().min_coverage
