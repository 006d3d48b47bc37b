"""Arms on top of the blanket without Blender: which vertices an arm is, how its
collider is split from the torso's and held up clear of the blanket while it drapes,
what the draw gives, and how the job's inputs and scene plan carry it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from farm.contract import BlanketPlacement, ClothSettings, SceneSettings
from farm.errors import DataError
from farm.sample.body_model import generate_smpl_model
from farm.scene import blanket_draw as bd
from farm.scene import body_parts as bp
from farm.scene import geometry
from farm.scene.job_inputs import JobInputs
from farm.scene.scene_plan import build_scene_plan
from tests.test_scene_plan import _inputs, _spec


@pytest.fixture(scope="module")
def model() -> dict:
    return generate_smpl_model("neutral")


def _axes() -> geometry.BedAxes:
    """A bed under a body lying face up: gravity along -y."""
    return geometry.BedAxes(
        origin=np.zeros(3),
        away=np.array([0.0, -1.0, 0.0]),
        up=np.array([0.0, 0.0, -1.0]),
        right=np.cross([0.0, -1.0, 0.0], [0.0, 0.0, -1.0]),
    )


def test_an_arm_is_the_vertices_skinned_to_its_shoulder_elbow_wrist_and_hand(model) -> None:
    vj = bp.vertex_joints(model["weights"])
    assert vj.shape == (len(model["v_template"]),) and vj.dtype == np.int8
    left = bp.limb_vertices(vj, ("left_arm",))
    right = bp.limb_vertices(vj, ("right_arm",))
    assert left.any() and right.any() and not (left & right).any()
    # SMPL's left is +x in its rest pose: the left arm's vertices lie out on that side.
    v = model["v_template"]
    assert v[left, 0].min() > 0.1 and v[right, 0].max() < -0.1
    with pytest.raises(ValueError, match="expected \\(V, 24\\)"):
        bp.vertex_joints(np.ones((5, 23)))


def test_the_colliders_split_at_the_shoulder_and_the_arm_is_held_clear_of_the_blanket(
    model,
) -> None:
    vj = bp.vertex_joints(model["weights"])
    faces = np.asarray(model["f"], np.int64)
    # Lying face up: the body's front (SMPL +z) towards the camera, which looks down -y.
    body = np.asarray(model["v_template"])[:, [0, 2, 1]] * [1.0, 1.0, -1.0]
    axes, drop = _axes(), 0.2
    limbs = bp.limbs_on_top(faces, vj, ("left_arm",), body, axes, drop)
    arm = limbs.vertices
    assert arm[limbs.limb_faces].all() and not arm[limbs.torso_faces].any()
    seam = len(faces) - len(limbs.torso_faces) - len(limbs.limb_faces)
    assert 0 < seam < 0.05 * len(faces)  # only the ring where the arm meets the shoulder
    # Held up, the arm's farthest point is CLEARANCE_M nearer the camera than the plane
    # the blanket starts in (drop in front of the body's nearest point).
    lifted = body + limbs.lift
    away = axes.coords(lifted)[:, 2]
    plane = axes.coords(body)[:, 2].min() - drop
    assert away[arm].max() == pytest.approx(plane - bp.CLEARANCE_M)
    np.testing.assert_allclose(limbs.lift / np.linalg.norm(limbs.lift), -axes.away)


def test_the_arm_is_up_while_the_blanket_drapes_and_down_before_it_settles(model) -> None:
    vj = bp.vertex_joints(model["weights"])
    faces = np.asarray(model["f"], np.int64)
    body = np.asarray(model["v_template"], np.float32)
    limbs = bp.limbs_on_top(faces, vj, ("right_arm",), body, _axes(), 0.1)
    timeline = np.repeat(body[None], bp.DOWN_BY_FRAME + 10, axis=0)
    out = limbs.timeline(timeline)
    shift = out - timeline  # row i is scene frame i + 1
    arm = limbs.vertices
    np.testing.assert_allclose(shift[: bp.HOLD_UNTIL_FRAME, arm], np.broadcast_to(
        limbs.lift, shift[: bp.HOLD_UNTIL_FRAME, arm].shape), atol=1e-6)  # fmt: skip
    assert not shift[:, ~arm].any()  # the torso never moves
    assert not shift[bp.DOWN_BY_FRAME - 1 :].any()  # down by DOWN_BY_FRAME, and after
    height = np.linalg.norm(shift[:, arm][:, 0], axis=1)
    assert (np.diff(height) <= 1e-7).all()  # lowered, never raised again
    steps = -np.diff(height)
    assert steps.max() < 0.1 * np.linalg.norm(limbs.lift)  # eased over the frames


def test_the_draw_leaves_each_arm_on_top_in_about_a_third_of_the_videos() -> None:
    base, cloth = BlanketPlacement(draw="varied"), ClothSettings()
    draws = [bd.draw_blanket(s, base, cloth, (0.6, 1.7)).limbs_over for s in range(600)]
    for arm in ("left_arm", "right_arm"):
        share = np.mean([arm in d for d in draws])
        assert abs(share - bd.ARM_ON_TOP_CHANCE) < 0.06, (arm, share)
    assert () in draws and ("left_arm", "right_arm") in draws
    # Without the limbs' vertices no arm is on top, and the other draws are the same.
    for s in range(20):
        a = bd.draw_blanket(s, base, cloth, (0.6, 1.7))
        b = bd.draw_blanket(s, base, cloth, (0.6, 1.7), limbs=False)
        assert b.limbs_over == () and b.model_copy(update={"limbs_over": a.limbs_over}) == a


def _with_arms(inputs: JobInputs) -> JobInputs:
    """The synthetic body with every vertex on its +x side skinned to the left arm."""
    v = inputs.vertices[0]
    vj = np.where(v[:, 0] > 0.15, 20, 0).astype(np.int8)
    return dataclasses.replace(inputs, vertex_joint=vj)


def _seed_with_left_arm_on_top(tmp_path: Path, inputs: JobInputs, scene: SceneSettings) -> int:
    return next(
        s for s in range(500) if "left_arm" in build_scene_plan(
            _spec(tmp_path, seed=s, scene=scene), inputs).blanket_draw.limbs_over
    )  # fmt: skip


def test_the_plan_of_a_draw_with_an_arm_on_top_settles_after_it_is_down(tmp_path: Path) -> None:
    inputs = _with_arms(_inputs(tmp_path))
    scene = SceneSettings.preset("varied")
    seed = _seed_with_left_arm_on_top(tmp_path, inputs, scene)
    plan = build_scene_plan(_spec(tmp_path, seed=seed, scene=scene), inputs)
    assert plan.limbs is not None and plan.limbs.vertices.sum() == (inputs.vertex_joint == 20).sum()
    cs = scene.cloth
    assert plan.settle_min == bp.DOWN_BY_FRAME + bp.SETTLE_AFTER_DOWN
    assert plan.settle_cap - plan.settle_min == cs.settle_max_frames - cs.settle_frames
    # The same seed on inputs that do not tell the arms' vertices: no arm on top.
    bare = build_scene_plan(_spec(tmp_path, seed=seed, scene=scene), _inputs(tmp_path))
    assert bare.limbs is None and bare.blanket_draw.limbs_over == ()
    assert bare.settle_min == cs.settle_frames
    # A fixed preset never has one.
    paper = build_scene_plan(_spec(tmp_path, seed=seed), inputs)
    assert paper.limbs is None and paper.blanket_draw is None


def test_a_body_model_with_no_vertex_on_the_arm_fails_as_bad_input(tmp_path: Path) -> None:
    """A broken SMPL file whose weights skin nothing to the arms: the job's plan names
    the model folder and the field, rather than failing in Blender."""
    inputs = _with_arms(_inputs(tmp_path))
    scene = SceneSettings.preset("varied")
    seed = _seed_with_left_arm_on_top(tmp_path, inputs, scene)
    armless = dataclasses.replace(inputs, vertex_joint=np.zeros_like(inputs.vertex_joint))
    with pytest.raises(DataError, match="key 'weights'.*left_arm") as err:
        build_scene_plan(_spec(tmp_path, seed=seed, scene=scene), armless)
    assert err.value.file == str(tmp_path)


def test_job_inputs_keep_the_vertices_joints_and_read_files_without_them(tmp_path: Path) -> None:
    inputs = _with_arms(_inputs(tmp_path))
    inputs.save(tmp_path / "a.npz")
    back = JobInputs.load(tmp_path / "a.npz")
    np.testing.assert_array_equal(back.vertex_joint, inputs.vertex_joint)
    np.testing.assert_array_equal(back.head(3).vertex_joint, inputs.vertex_joint)
    old = dataclasses.replace(inputs, vertex_joint=None)
    old.save(tmp_path / "b.npz")
    assert JobInputs.load(tmp_path / "b.npz").vertex_joint is None
    with pytest.raises(ValueError, match="vertex_joint has shape"):
        dataclasses.replace(inputs, vertex_joint=inputs.vertex_joint[:-1])


def test_an_arm_the_body_hides_from_the_camera_stays_under_the_blanket(model) -> None:
    vj = bp.vertex_joints(model["weights"])
    standing = np.asarray(model["v_template"], np.float64)  # SMPL: y up, facing +z
    # Seen from the front (the camera on +z looking down -z) both arms are in view.
    front = geometry.BedAxes(
        origin=np.zeros(3),
        away=np.array([0.0, 0.0, -1.0]),
        up=np.array([0.0, 1.0, 0.0]),
        right=np.cross([0.0, 0.0, -1.0], [0.0, 1.0, 0.0]),
    )
    assert bp.limbs_behind_body(vj, standing, front) == ()
    # Seen from the left side (the camera on +x), the right arm is behind the torso.
    side = geometry.BedAxes(
        origin=np.zeros(3),
        away=np.array([-1.0, 0.0, 0.0]),
        up=np.array([0.0, 1.0, 0.0]),
        right=np.cross([-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]),
    )
    assert bp.limbs_behind_body(vj, standing, side) == ("right_arm",)
    # A draw that puts it on top leaves it under the blanket and says so; the rest of
    # the draw is the seed's.
    base, cloth = BlanketPlacement(draw="varied"), ClothSettings()
    seed = next(
        s for s in range(200) if bd.draw_blanket(s, base, cloth, (0.6, 1.7)).limbs_over == (
            "left_arm", "right_arm")
    )  # fmt: skip
    free = bd.draw_blanket(seed, base, cloth, (0.6, 1.7))
    kept = bd.draw_blanket(seed, base, cloth, (0.6, 1.7), behind=("right_arm",))
    assert kept.limbs_over == ("left_arm",) and kept.limbs_behind == ("right_arm",)
    assert kept.model_copy(update={"limbs_over": free.limbs_over, "limbs_behind": ()}) == free
