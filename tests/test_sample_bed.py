"""The sample's in-bed scenes (``farm sample --scenes bed``): patients lying on a ward
bed in 3DPW's exact format, seen from high on the wall at the foot of the bed, moving
as patients do; it passes the readers' and the job's input checks, and the scene plan
lays the bed under the person with gravity the world's own down."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from farm.contract import JobSpec, SceneSettings
from farm.dataset.body import BodyModel
from farm.dataset.threedpw import PER_SUBJECT_KEYS, load_sequence
from farm.sample import motion, write_sample
from farm.sample.sequence import SCENE_SETS
from farm.scene.job_inputs import output_frame_count, prepare_job_inputs
from farm.scene.scene_plan import build_scene_plan, check_inputs

BED = "ward_bed_00"
N = 40
BED_HEIGHT = motion.Patient((0.0, 0.0)).bed_height_m


#: The bed scenes and their splits.
BEDS = {BED: "train", "ward_bed_01": "validation"}


@pytest.fixture(scope="module")
def bed_sample(tmp_path_factory):
    return write_sample(
        tmp_path_factory.mktemp("bed"), n_frames=N, width=90, height=160, scenes="bed"
    )


@pytest.fixture(scope="module", params=list(BEDS))
def bed(request, bed_sample):
    info = bed_sample
    seq = info.sequence(request.param)
    data = load_sequence(seq.path)  # the validating 3DPW reader
    s = data.subjects[0]
    body = BodyModel.from_dir(info.smpl_dir, s.gender).forward(s.poses, s.betas, s.trans)
    return info, seq, data, body


def test_bed_is_its_own_scene_set_and_in_full_bed() -> None:
    assert SCENE_SETS["bed"] == (BED, "ward_bed_01")
    assert set(SCENE_SETS["full_bed"]) == {*SCENE_SETS["full"], *SCENE_SETS["bed"]}


def test_the_bed_scene_has_every_3dpw_key_and_shape(bed) -> None:
    info, seq, _, _ = bed
    with seq.path.open("rb") as fh:
        raw = pickle.load(fh, encoding="latin1")
    assert raw["sequence"] == seq.name and seq.split == BEDS[seq.name]
    assert raw["cam_poses"].shape == (N, 4, 4) and raw["cam_intrinsics"].shape == (3, 3)
    for key in PER_SUBJECT_KEYS:
        assert isinstance(raw[key], list) and len(raw[key]) == 1, key
    shapes = {"poses": (N, 72), "trans": (N, 3), "poses2d": (N, 3, 18), "jointPositions": (N, 72)}
    for key, shape in shapes.items():
        assert raw[key][0].shape == shape, key
    assert raw["campose_valid"][0].all()
    images = sorted((info.dataset_root / "imageFiles" / seq.name).glob("image_*.jpg"))
    assert len(images) == N


def test_the_patient_lies_on_the_mattress_on_their_back(bed) -> None:
    _, _, _, body = bed
    j = body.joints.astype(np.float64)
    axis = j[:, 15] - (j[:, 7] + j[:, 8]) / 2  # ankles to head
    tilt = np.abs(axis[:, 1]) / np.linalg.norm(axis, axis=1)
    assert tilt.max() < 0.25  # horizontal, within about 15 degrees
    np.testing.assert_allclose(body.vertices[:, :, 1].min(axis=1), BED_HEIGHT, atol=1e-4)
    # Face up at the start: the front of the standing body (+z) points up.
    R0 = Rotation.from_rotvec(np.asarray(bed[2].subjects[0].poses[0, :3]))
    assert R0.apply([0.0, 0.0, 1.0])[1] > 0.95


def test_the_patient_moves_as_patients_do(bed) -> None:
    _, _, data, body = bed
    s = data.subjects[0]
    # Turns: the front rolls towards one side and back.
    front = Rotation.from_rotvec(np.asarray(s.poses[:, :3])).apply([0.0, 0.0, 1.0])
    roll = np.arccos(np.clip(front[:, 1], -1, 1))
    assert roll.max() > 0.35 and roll[0] < 0.05
    # Small limb movements: every joint moves, none fast; the pelvis stays in bed.
    j = body.joints.astype(np.float64)
    speed = np.linalg.norm(np.diff(j, axis=0), axis=2) * motion.FPS
    assert speed.max() < 2.0
    travel = np.ptp(j[:, [4, 5, 20, 21]], axis=0).max(axis=1)  # knees and wrists
    assert (travel > 0.03).all()
    assert np.ptp(np.asarray(s.trans)[:, [0, 2]], axis=0).max() < 0.15


def test_a_ward_camera_looks_down_on_the_bed_and_sees_the_person(bed) -> None:
    info, _, data, body = bed
    cam = np.asarray(data.cam_poses, dtype=np.float64)
    R, t = cam[:, :3, :3], cam[:, :3, 3]
    centres = -np.einsum("nji,nj->ni", R, t)
    assert (centres[:, 1] > BED_HEIGHT + 1.0).all()
    forward = R[:, 2]  # OpenCV: the camera looks down its +z
    assert (np.rad2deg(np.arcsin(-forward[:, 1])) > 30).all()
    assert np.abs(centres - centres[0]).max() < 0.02  # a fixed camera
    K = np.asarray(data.K)
    pts = np.einsum("nij,nkj->nki", R, body.joints.astype(np.float64)) + t[:, None]
    uv = pts @ K.T
    uv = uv[..., :2] / uv[..., 2:]
    assert (uv[..., 0] > 0).all() and (uv[..., 0] < info.width).all()
    assert (uv[..., 1] > 0).all() and (uv[..., 1] < info.height).all()


def test_the_job_s_input_checks_pass_and_the_bed_lies_under_the_person(bed) -> None:
    info, seq, _, _ = bed
    spec = JobSpec(
        dataset_root=info.dataset_root,
        smpl_dir=info.smpl_dir,
        split=seq.split,
        sequence=seq.name,
        subject=0,
        start_frame=0,
        seed=7,
        output_dir=info.root / "out",
        scene=SceneSettings.preset("varied"),
    )
    inputs = prepare_job_inputs(spec)
    n_out = output_frame_count(spec, inputs)
    check_inputs(spec, inputs, n_out, seq.path)
    plan = build_scene_plan(spec, inputs)
    # The job's world is the camera-shifted 3DPW world, unrotated: the bed's normal is
    # the world's vertical and gravity pulls down into the mattress.
    assert plan.axes.away[1] < -0.95
    assert plan.gravity[1] < -9.0
    assert plan.blanket_draw is not None


def test_the_ward_camera_sees_a_room_around_the_bed_not_a_sky(bed) -> None:
    """The frames' background is a ward room (floor, walls, ceiling): the top rows of
    the image, above the bed, show its walls, not the outdoor scenes' sky and ground."""
    from farm.sample import images
    from farm.sample.sequence import _scenes, _ward_room

    info, seq, data, _ = bed
    cam = np.asarray(data.cam_poses, dtype=np.float64)
    K = np.asarray(data.K)
    (plan,) = [s for s in _scenes() if s.name == seq.name]
    room = _ward_room(plan, cam)
    w, h = info.width, info.height
    frame = images.render_room(K, cam[0, :3, :3], cam[0, :3, 3], w, h, room)
    sky = images.render_background(K, cam[0, :3, :3], cam[0, :3, 3], w, h)
    top = frame[: h // 5].reshape(-1, 3).astype(float)
    # The walls' pale green-grey, not the sky's blue (BGR: blue well above red).
    assert np.abs(top.mean(axis=0) - [196, 214, 206]).max() < 40, top.mean(axis=0)
    assert np.abs(sky[: h // 5].astype(float) - frame[: h // 5]).mean() > 20  # not outdoors
    # The written JPEG is that room wherever no body or bed is drawn over it.
    import cv2

    jpg = cv2.imread(str(info.dataset_root / "imageFiles" / seq.name / "image_00000.jpg"))
    assert np.abs(jpg[: h // 8].astype(float) - frame[: h // 8]).mean() < 8
    # A camera outside the room is refused, not drawn from outside.
    away = cam[0, :3, 3] + cam[0, :3, :3] @ np.array([0.0, 0.0, 50.0])
    with pytest.raises(ValueError, match="outside the room"):
        images.render_room(K, cam[0, :3, :3], away, w, h, room)
