"""Write a small dataset in 3DPW's exact layout, with its own SMPL models.

Neither 3DPW nor SMPL can ship with the project, yet the farm, the Blender job, the
export and the tests must run on data of exactly their formats: ``write_sample`` writes
sequence files with every key the real ones have and frames rendered from them through
the generated models (ARCHITECTURE.md, "The sample").
"""

from __future__ import annotations

import json
import pickle
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from farm.dataset.body import BodyFrames, BodyModel
from farm.dataset.threedpw import IMAGE_DIR, PER_SUBJECT_KEYS, SEQUENCE_DIR, image_path
from farm.sample import images, motion
from farm.sample.body_mesh import vertex_normals
from farm.sample.body_model import write_smpl_models
from farm.sample.defaults import DEFAULT_FRAMES, DEFAULT_HEIGHT, DEFAULT_WIDTH
from farm.sample.displace import GtDisplacement, apply_displacement, check_displacements

INVALID_STRETCH = 6
JPEG_QUALITY = 92
#: Written in the sample's root when ground truth was displaced: what was changed.
DISPLACEMENTS_FILE = "displaced_ground_truth.json"

#: OpenPose's 18 keypoints (3DPW's poses2d order) from smplx's 45 output joints.
OPENPOSE18_FROM_SMPLX: tuple[int, ...] = (
    24, 12, 17, 19, 21, 16, 18, 20, 2, 5, 8, 1, 4, 7, 25, 26, 27, 28,
)  # fmt: skip


@dataclass(frozen=True)
class _SubjectPlan:
    walker: motion.Person
    gender_code: str  # 'm' | 'f' as 3DPW writes it
    palette: images.Palette


@dataclass(frozen=True)
class _ScenePlan:
    split: str
    name: str
    subjects: tuple[_SubjectPlan, ...]
    camera_offset: tuple[float, float, float]
    camera_travel: tuple[float, float, float]
    invalid_subject: int | None  # which subject gets the invalid camera-pose stretch


def _scenes() -> tuple[_ScenePlan, ...]:
    return (
        _ScenePlan(
            split="test",
            name="courtyard_pair_00",
            subjects=(
                _SubjectPlan(motion.Walker((-0.9, 0.35), 80.0), "m", images.PALETTES[0]),
                _SubjectPlan(
                    motion.Walker((-0.25, -0.6), 80.0, speed_m_s=1.1, phase=1.7),
                    "f",
                    images.PALETTES[1],
                ),
            ),
            camera_offset=(-0.4, 0.45, 3.2),
            camera_travel=(1.2, -0.1, -0.3),
            invalid_subject=0,
        ),
        _ScenePlan(
            split="train",
            name="outdoors_solo_00",
            subjects=(
                _SubjectPlan(
                    motion.Walker((0.3, -0.8), 15.0, speed_m_s=1.0, phase=0.6),
                    "f",
                    images.PALETTES[2],
                ),
            ),
            camera_offset=(1.0, 0.4, 3.4),
            camera_travel=(-1.5, 0.0, 0.1),
            invalid_subject=None,
        ),
        _ScenePlan(
            split="validation",
            name="downtown_standing_00",
            subjects=(_SubjectPlan(motion.Stander((0.0, 0.0), 0.0), "m", images.PALETTES[0]),),
            camera_offset=(0.15, 0.45, 3.0),
            camera_travel=(0.6, 0.0, 0.0),
            invalid_subject=None,
        ),
        _ScenePlan(
            split="validation",
            name="courtyard_standing_00",
            subjects=(
                _SubjectPlan(
                    motion.Stander((0.0, 0.0), 90.0, sway_hz=0.3, phase=1.1),
                    "f",
                    images.PALETTES[1],
                ),
            ),
            camera_offset=(-0.2, 0.4, 3.1),
            camera_travel=(-0.5, 0.0, 0.2),
            invalid_subject=None,
        ),
        # A ward or sleep-lab camera: high on the wall at the foot of the bed, a little
        # to one side, looking down along the bed; fixed, not hand-held.
        _bed_scene(
            "train",
            "ward_bed_00",
            _SubjectPlan(motion.Patient((0.0, 0.0), 0.0, phase=0.4), "f", images.PALETTES[2]),
            camera_offset=(0.3, 1.3, 1.55),
        ),
        # A monitoring camera high in the corner at the foot of the bed, on the other
        # side and steeper than the ward's (the paper's positioning reads the bed from
        # the camera: a camera looking across the bed would tilt it), on a patient who
        # rolls towards their right.
        _bed_scene(
            "validation",
            "ward_bed_01",
            _SubjectPlan(
                motion.Patient((0.0, 0.0), -10.0, turn=-0.55, turn_start_s=0.6, phase=2.1),
                "m",
                images.PALETTES[0],
            ),
            camera_offset=(-0.5, 1.8, 1.3),
        ),
    )


def _bed_scene(
    split: str, name: str, patient: _SubjectPlan, camera_offset: tuple[float, float, float]
) -> _ScenePlan:
    """A patient alone in bed, seen by a fixed camera."""
    return _ScenePlan(
        split=split,
        name=name,
        subjects=(patient,),
        camera_offset=camera_offset,
        camera_travel=(0.0, 0.0, 0.0),
        invalid_subject=None,
    )


#: Which sequences ``write_sample`` writes: ``default`` (a walking pair seen from the
#: side with a stretch of invalid camera poses, one subject walking towards the camera)
#: keeps tests cheap; ``full`` adds a calm subject standing square to the camera and one
#: standing sideways (bench/bench_fidelity.py, ``farm sample --scenes full``); ``bed``
#: two patients lying in bed, each seen from high at the foot of the bed, from either
#: side (``full_bed``: ``full`` and ``bed``).
SCENE_SETS: dict[str, tuple[str, ...]] = {
    "default": ("courtyard_pair_00", "outdoors_solo_00"),
    "full": (
        "courtyard_pair_00",
        "outdoors_solo_00",
        "downtown_standing_00",
        "courtyard_standing_00",
    ),
    "calm": ("downtown_standing_00", "courtyard_standing_00"),
    "bed": ("ward_bed_00", "ward_bed_01"),
    "full_bed": (
        "courtyard_pair_00",
        "outdoors_solo_00",
        "downtown_standing_00",
        "courtyard_standing_00",
        "ward_bed_00",
        "ward_bed_01",
    ),
}


def _selected_scenes(scenes: str) -> tuple[_ScenePlan, ...]:
    if scenes not in SCENE_SETS:
        raise ValueError(f"unknown scene set {scenes!r}; expected one of {list(SCENE_SETS)}")
    wanted = SCENE_SETS[scenes]
    return tuple(s for s in _scenes() if s.name in wanted)


@dataclass(frozen=True)
class SampleSequence:
    """One written sequence, with what tests need to know about it."""

    split: str
    name: str
    path: Path
    genders: tuple[str, ...]  # 3DPW codes, per subject
    invalid_frames: tuple[tuple[int, ...], ...]  # per subject: frames with campose_valid False
    #: Ground truth moved on purpose in this sequence (in the order given).
    displaced: tuple[GtDisplacement, ...] = ()

    @property
    def n_subjects(self) -> int:
        return len(self.genders)


@dataclass(frozen=True)
class SampleInfo:
    """What :func:`write_sample` wrote."""

    root: Path
    dataset_root: Path  # root/3DPW
    smpl_dir: Path  # root/smpl
    n_frames: int
    width: int
    height: int
    seed: int
    sequences: tuple[SampleSequence, ...]
    smpl_files: dict[str, Path]
    #: Ground truth moved on purpose (``write_sample(displace=...)``), in the order given;
    #: also written to ``root / DISPLACEMENTS_FILE`` when there are any.
    displaced: tuple[GtDisplacement, ...] = ()

    def sequence(self, name: str) -> SampleSequence:
        for s in self.sequences:
            if s.name == name:
                return s
        raise KeyError(name)


def _invalid_stretch(n_frames: int) -> tuple[int, ...]:
    length = max(1, min(INVALID_STRETCH, n_frames // 4))
    start = n_frames // 2 - length // 2
    return tuple(range(start, start + length))


def write_sample(
    out: Path,
    *,
    n_frames: int = DEFAULT_FRAMES,
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
    seed: int = 0,
    scenes: str = "default",
    displace: Iterable[GtDisplacement] = (),
) -> SampleInfo:
    """Write the sample dataset and SMPL models under ``out`` (see the module doc);
    ``scenes`` names a set of :data:`SCENE_SETS`; ``displace`` moves subjects' stored
    ground truth over stretches of frames (:mod:`farm.sample.displace`), checked
    against the scenes before anything is written (:class:`DisplacementError`)."""
    if n_frames < 8:
        raise ValueError(f"n_frames must be at least 8, got {n_frames}")
    if width < 64 or height < 64:
        raise ValueError(f"image size must be at least 64x64, got {width}x{height}")
    selected = _selected_scenes(scenes)
    displaced = tuple(displace)
    check_displacements(displaced, {s.name: len(s.subjects) for s in selected}, n_frames)
    out = Path(out)
    dataset_root = out / "3DPW"
    smpl_dir = out / "smpl"
    smpl_files = write_smpl_models(smpl_dir)
    rng = np.random.default_rng(seed)
    models = {code: BodyModel.from_dir(smpl_dir, code) for code in ("m", "f")}
    written = []
    for scene in selected:
        mine = tuple(d for d in displaced if d.sequence == scene.name)
        written.append(
            _write_scene(scene, dataset_root, models, n_frames, width, height, rng, mine)
        )
    _record_displacements(out, displaced)
    return SampleInfo(
        root=out,
        dataset_root=dataset_root,
        smpl_dir=smpl_dir,
        n_frames=n_frames,
        width=width,
        height=height,
        seed=seed,
        sequences=tuple(written),
        smpl_files=smpl_files,
        displaced=displaced,
    )


def _record_displacements(out: Path, displaced: tuple[GtDisplacement, ...]) -> None:
    """What was changed, for a person or a test reading the sample later; a sample
    written again without displacements into the same folder drops the old record."""
    path = out / DISPLACEMENTS_FILE
    if not displaced:
        path.unlink(missing_ok=True)
        return
    record = {
        "about": "stored ground truth (poses' global orientation, trans, jointPositions,"
        " poses_60Hz, trans_60Hz) moved on purpose; images and poses2d show the true person",
        "displaced": [d.model_dump(mode="json") for d in displaced],
    }
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=2) + "\n")
    tmp.replace(path)


def _ground(frames: BodyFrames) -> np.ndarray:
    """Per-frame lift (N,) that puts the lowest vertex on the ground (y = 0)."""
    return -frames.vertices[:, :, 1].min(axis=1).astype(np.float64)


def _write_scene(
    scene: _ScenePlan,
    dataset_root: Path,
    models: dict[str, BodyModel],
    n: int,
    width: int,
    height: int,
    rng: np.random.Generator,
    displaced: tuple[GtDisplacement, ...] = (),
) -> SampleSequence:
    times = np.arange(n) / motion.FPS
    # img_frame_ids as in 3DPW: frame k's row in the 60 Hz arrays, about 2 k (from a
    # small offset); the 60 Hz samples share the video's timeline, so that row
    # frame_ids[k] is at times[k], and run a little past the last id.
    offset = 3
    frame_ids = 2 * np.arange(n, dtype=np.int64) + offset
    times60 = (np.arange(int(frame_ids[-1]) + 3) - offset) / (2 * motion.FPS)
    subjects = []
    for plan in scene.subjects:
        model = models[plan.gender_code]
        betas = np.clip(rng.normal(0.0, 0.7, 10), -1.5, 1.5)
        poses = motion.walking_poses(plan.walker, times)
        trans = motion.walking_ground_track(plan.walker, times)
        body = model.forward(poses, betas, trans)
        lift = _ground(body) + _bed_height(plan.walker)
        trans[:, 1] = lift
        shift = np.zeros((n, 1, 3), np.float32)
        shift[:, 0, 1] = lift
        body = BodyFrames(body.vertices + shift, body.joints + shift, body.keypoints + shift)
        subjects.append((plan, model, betas, poses, trans, body))

    roots = np.mean([b.joints[:, 0] for *_, b in subjects], axis=0).astype(np.float64)
    targets = roots.copy()
    targets[:, 1] = roots[:, 1].mean() + 0.05
    cam_poses = motion.camera_path(
        targets,
        offset=np.asarray(scene.camera_offset),
        travel=np.asarray(scene.camera_travel),
        rng=rng,
    )
    K = motion.intrinsics(width, height, rng)

    image_dir = dataset_root / IMAGE_DIR / scene.name
    image_dir.mkdir(parents=True, exist_ok=True)
    beds = [
        _bed_mesh(plan.walker) for plan in scene.subjects if isinstance(plan.walker, motion.Patient)
    ]
    room = _ward_room(scene, cam_poses) if beds else None
    for i in range(n):
        R, t = cam_poses[i, :3, :3], cam_poses[i, :3, 3]
        if room is None:
            frame = images.render_background(K, R, t, width, height)
        else:
            frame = images.render_room(K, R, t, width, height, room)
        draws = beds + [
            images.MeshDraw(
                body.vertices[i].astype(np.float64),
                model.model.f,
                plan.palette.vertex_colors(model.model.weights.argmax(axis=1)),
            )
            for plan, model, _, _, _, body in subjects
        ]
        images.draw_meshes(frame, draws, K, R, t)
        path = image_path(dataset_root, scene.name, i)
        if not cv2.imwrite(str(path), frame, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]):
            raise OSError(f"could not write {path}")

    invalid = _invalid_stretch(n)
    per_subject: dict[str, list[object]] = {k: [] for k in PER_SUBJECT_KEYS}
    invalid_frames = []
    for si, (plan, model, betas, poses, trans, body) in enumerate(subjects):
        valid = np.ones(n, dtype=bool)
        if scene.invalid_subject == si:
            valid[list(invalid)] = False
        invalid_frames.append(tuple(np.flatnonzero(~valid).tolist()))
        trans60 = np.stack([np.interp(times60, times, trans[:, k]) for k in range(3)], axis=1)
        shaped = model.model.v_template + model.model.shapedirs[:, :, :10] @ betas
        clothed = shaped + 0.008 * vertex_normals(shaped, model.model.f)
        per_subject["genders"].append(plan.gender_code)
        per_subject["poses"].append(poses)
        per_subject["trans"].append(trans)
        per_subject["betas"].append(betas)
        per_subject["campose_valid"].append(valid)
        per_subject["poses2d"].append(_poses2d(body, cam_poses, K, width, height, rng))
        per_subject["jointPositions"].append(body.joints.reshape(n, -1).astype(np.float64))
        per_subject["poses_60Hz"].append(motion.walking_poses(plan.walker, times60))
        per_subject["trans_60Hz"].append(trans60)
        per_subject["betas_clothed"].append(betas + rng.normal(0.0, 0.05, 10))
        per_subject["v_template_clothed"].append(clothed)
        per_subject["texture_maps"].append(_texture(plan.palette, rng))
    # After the images and poses2d: those keep showing the true person.
    for d in displaced:
        keys = ("poses", "trans", "jointPositions", "poses_60Hz", "trans_60Hz")
        apply_displacement(d, {k: per_subject[k][d.subject] for k in keys}, frame_ids)

    data: dict[str, object] = {
        "sequence": scene.name,
        "img_frame_ids": frame_ids,
        "cam_intrinsics": K,
        "cam_poses": cam_poses,
        **per_subject,
    }
    seq_dir = dataset_root / SEQUENCE_DIR / scene.split
    seq_dir.mkdir(parents=True, exist_ok=True)
    path = seq_dir / f"{scene.name}.pkl"
    tmp = path.with_suffix(".pkl.tmp")
    with tmp.open("wb") as fh:
        pickle.dump(data, fh, protocol=2)
    tmp.replace(path)
    return SampleSequence(
        split=scene.split,
        name=scene.name,
        path=path,
        genders=tuple(p.gender_code for p in scene.subjects),
        invalid_frames=tuple(invalid_frames),
        displaced=displaced,
    )


#: The ward room around a bed: how far its walls stand from the mattress's sides and
#: its head end, and behind the camera (metres).
ROOM_SIDE_M = 1.6
ROOM_HEAD_M = 0.35
ROOM_BEHIND_CAMERA_M = 0.4


def _ward_room(scene: _ScenePlan, cam_poses: np.ndarray) -> images.Room:
    """The room of a scene with a bed: the wall behind the head of the (first) bed, the
    others around the beds and the camera's whole path."""
    patients = [p.walker for p in scene.subjects if isinstance(p.walker, motion.Patient)]
    w, length = BED_SIZE_M
    corners = []
    for patient in patients:
        centre, head, side = _bed_frame(patient)
        for a in (-0.5, 0.5):
            for b in (-0.5, 0.5):
                corners.append(centre + a * w * side + b * length * head)
    pts = np.asarray(corners)
    centres = -np.einsum("nji,nj->ni", cam_poses[:, :3, :3], cam_poses[:, :3, 3])  # -R^T t
    x0 = min(pts[:, 0].min() - ROOM_SIDE_M, centres[:, 0].min() - ROOM_BEHIND_CAMERA_M)
    x1 = max(pts[:, 0].max() + ROOM_SIDE_M, centres[:, 0].max() + ROOM_BEHIND_CAMERA_M)
    z0 = min(pts[:, 2].min() - ROOM_HEAD_M, centres[:, 2].min() - ROOM_BEHIND_CAMERA_M)
    z1 = max(pts[:, 2].max() + ROOM_HEAD_M, centres[:, 2].max() + ROOM_BEHIND_CAMERA_M)
    top = max(2.8, centres[:, 1].max() + 0.4)
    return images.Room(float(x0), float(x1), float(z0), float(z1), float(top))


def _bed_height(person: motion.Person) -> float:
    """How far above the floor the person's lowest point is: a patient's mattress top."""
    return person.bed_height_m if isinstance(person, motion.Patient) else 0.0


#: The sample's ward bed: mattress width and length (m), and how far past the pelvis
#: towards the head its middle lies; its colours (BGR): the sheet on top, the sides.
BED_SIZE_M = (0.95, 2.05)
BED_HEAD_SHIFT_M = 0.12
BED_TOP_BGR = (222.0, 226.0, 230.0)
BED_SIDE_BGR = (150.0, 140.0, 130.0)


def _bed_frame(patient: motion.Patient) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The patient's mattress on the floor: the middle of its footprint, and the unit
    vectors towards its head and across it."""
    head = patient.direction
    side = np.cross([0.0, 1.0, 0.0], head)
    centre = np.array([patient.start[0], 0.0, patient.start[1]]) + BED_HEAD_SHIFT_M * head
    return centre, head, side


def _bed_mesh(patient: motion.Patient) -> images.MeshDraw:
    """The patient's mattress, a box from the floor to ``bed_height_m``, its faces
    divided into small triangles (the sample's painter sorts by triangle)."""
    centre, head, side = _bed_frame(patient)
    w, length = BED_SIZE_M
    h = patient.bed_height_m
    up = np.array([0.0, 1.0, 0.0])
    # Each face: a corner and two edges whose cross product points out of the box.
    lo = centre - 0.5 * w * side - 0.5 * length * head
    W, L, H = w * side, length * head, h * up
    faces = [
        (lo + H, W, L, BED_TOP_BGR),
        (lo, L, H, BED_SIDE_BGR),
        (lo + W, H, L, BED_SIDE_BGR),
        (lo, H, W, BED_SIDE_BGR),
        (lo + L, W, H, BED_SIDE_BGR),
    ]
    verts, tris, cols = [], [], []
    for corner, a, b, colour in faces:
        if np.cross(a, b) @ (corner + 0.5 * a + 0.5 * b - centre - 0.5 * H) < 0:
            a, b = b, a  # make the winding face outwards
        na = max(2, int(np.ceil(np.linalg.norm(a) / 0.1)))
        nb = max(2, int(np.ceil(np.linalg.norm(b) / 0.1)))
        i, j = np.meshgrid(np.arange(na + 1), np.arange(nb + 1), indexing="ij")
        pts = corner + (i.ravel()[:, None] / na) * a + (j.ravel()[:, None] / nb) * b
        base = sum(len(v) for v in verts)
        idx = np.arange((na + 1) * (nb + 1)).reshape(na + 1, nb + 1) + base
        v00, v10 = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
        v11, v01 = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
        tris.append(np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)]))
        verts.append(pts)
        cols.append(np.tile(colour, (len(pts), 1)))
    return images.MeshDraw(np.concatenate(verts), np.concatenate(tris), np.concatenate(cols))


def _poses2d(
    body: BodyFrames,
    cam_poses: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """(N, 3, 18) OpenPose keypoints: projected joints with detector-like noise.

    Rows are x, y, confidence; a keypoint outside the image or behind the camera is
    all zeros, as 3DPW stores failed detections.
    """
    n = len(body.keypoints)
    pts = body.keypoints[:, list(OPENPOSE18_FROM_SMPLX)].astype(np.float64)
    R, t = cam_poses[:, :3, :3], cam_poses[:, :3, 3]
    cam = np.einsum("nij,nkj->nki", R, pts) + t[:, None, :]
    uvw = cam @ K.T
    uv = uvw[..., :2] / np.maximum(uvw[..., 2:3], 1e-9)
    uv += rng.normal(0.0, 0.8, uv.shape)
    conf = np.clip(rng.normal(0.85, 0.08, (n, 18)), 0.3, 1.0)
    ok = (cam[..., 2] > 0.1) & (uv[..., 0] >= 0) & (uv[..., 0] < width)
    ok &= (uv[..., 1] >= 0) & (uv[..., 1] < height)
    out = np.zeros((n, 3, 18))
    out[:, 0] = np.where(ok, uv[..., 0], 0.0)
    out[:, 1] = np.where(ok, uv[..., 1], 0.0)
    out[:, 2] = np.where(ok, conf, 0.0)
    return out


def _texture(palette: images.Palette, rng: np.random.Generator, size: int = 128) -> np.ndarray:
    """A small RGB texture image in the subject's colours (3DPW ships one per actor)."""
    tex = np.zeros((size, size, 3), np.float64)
    tex[: size // 2] = palette.shirt[::-1]
    tex[size // 2 :] = palette.trousers[::-1]
    tex[:, : size // 8] = palette.skin[::-1]
    tex += rng.normal(0.0, 6.0, tex.shape)
    return np.clip(tex, 0, 255).astype(np.uint8)
