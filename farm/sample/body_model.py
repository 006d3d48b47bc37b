"""A stand-in SMPL model, generated here, in the official files' key layout.

The real SMPL model is licensed and cannot ship, yet every stage must run on a model of
exactly its format: this module rigs the generated surface (:mod:`farm.sample.body_mesh`)
like SMPL (skinning weights, joint regressor, ten shape and the pose-corrective
directions; male, female and neutral) and writes protocol-2 pickles of plain arrays that
``smplx.SMPL`` and the farm's own reader open (ARCHITECTURE.md, "The sample").
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy import sparse
from scipy.optimize import lsq_linear
from scipy.spatial import cKDTree

from farm.dataset.smpl_layout import N_JOINTS, PARENTS, ROOT_PARENT_CODE
from farm.sample.body_mesh import BodyMesh, build_body_mesh, vertex_normals
from farm.sample.skeleton import TIPS, neutral_joints

GENDERS: tuple[str, ...] = ("neutral", "male", "female")
N_BETAS = 10
N_POSE_BASIS = 207

#: The proportion parameters a body is made from (1.0 = neutral).
SHAPE_PARAMS: tuple[str, ...] = (
    "height",
    "girth",
    "leg_length",
    "shoulder_width",
    "hip_width",
    "arm_length",
    "torso_length",
    "belly",
    "head_size",
    "limb_girth",
)

#: How much one unit of each beta changes its proportion parameter.
BETA_STEP: tuple[float, ...] = (0.035, 0.06, 0.03, 0.04, 0.04, 0.03, 0.03, 0.06, 0.03, 0.05)

GENDER_PARAMS: dict[str, tuple[float, ...]] = {
    "neutral": (1.0,) * len(SHAPE_PARAMS),
    "male": (1.03, 1.03, 1.0, 1.09, 0.94, 1.02, 1.02, 1.0, 1.02, 1.05),
    "female": (0.96, 0.97, 1.02, 0.91, 1.10, 0.98, 0.98, 0.98, 0.98, 0.95),
}

_WEIGHT_DIFFUSION_STEPS = 10
_MAX_INFLUENCES = 4
_POSE_BULGE = 0.15  # corrective bulge at 90 degrees, as a fraction of the limb radius


@dataclass(frozen=True)
class _Rig:
    """What all genders share: topology, weights, regressor, and bone set-up."""

    mesh: BodyMesh
    weights: np.ndarray  # (V, 24)
    j_regressor: sparse.csc_matrix  # (24, V)
    bone_start: np.ndarray  # (24, 3) neutral
    bone_end: np.ndarray  # (24, 3) neutral


def _bone_ends(joints: np.ndarray, tips: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Each joint's bone: the segment that rotates with it (pelvis: hip to hip)."""
    start = joints.copy()
    end = np.zeros_like(joints)
    for j in range(N_JOINTS):
        if j == 0:
            start[j], end[j] = joints[2], joints[1]
        elif j == 9:
            end[j] = joints[12]
        elif j in tips:
            end[j] = tips[j]
        else:
            end[j] = joints[[c for c, p in enumerate(PARENTS) if p == j][0]]
    return start, end


@lru_cache(maxsize=1)
def _rig() -> _Rig:
    mesh = build_body_mesh()
    joints = neutral_joints()
    start, end = _bone_ends(joints, {k: np.asarray(v) for k, v in TIPS.items()})
    return _Rig(
        mesh=mesh,
        weights=_skinning_weights(mesh),
        j_regressor=_joint_regressor(mesh.vertices, joints),
        bone_start=start,
        bone_end=end,
    )


def _skinning_weights(mesh: BodyMesh) -> np.ndarray:
    """One-hot body-part weights, diffused over the surface, top four kept."""
    n = len(mesh.vertices)
    w = np.zeros((n, N_JOINTS))
    w[np.arange(n), mesh.labels] = 1.0
    f = mesh.faces
    i = f[:, [0, 1, 2, 1, 2, 0]].ravel()
    j = f[:, [1, 2, 0, 0, 1, 2]].ravel()
    adj = sparse.coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)).tocsr()
    adj.data[:] = 1.0
    adj = adj + sparse.identity(n, format="csr")
    avg = sparse.diags(1.0 / np.asarray(adj.sum(axis=1)).ravel()) @ adj
    for _ in range(_WEIGHT_DIFFUSION_STEPS):
        w = avg @ w
    keep = np.argsort(-w, axis=1)[:, :_MAX_INFLUENCES]
    out = np.zeros_like(w)
    rows = np.arange(n)[:, None]
    out[rows, keep] = w[rows, keep]
    return out / out.sum(axis=1, keepdims=True)


def _convex_weights(verts: np.ndarray, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Spread-out non-negative weights over nearby vertices whose mean is ``point``.

    Bounded least squares: stay close to uniform weights over the k nearest vertices
    (so the joint depends on a whole ring of skin, like SMPL's regressor) while the
    heavily weighted constraint rows make the weighted mean hit the point.
    """
    tree = cKDTree(verts)
    for k in (32, 64, 128, 256):
        _, idx = tree.query(point, k=k)
        a = np.vstack([verts[idx].T, np.ones(k)])
        b = np.concatenate([point, [1.0]])
        mu = 1e4
        system = np.vstack([mu * a, np.eye(k)])
        rhs = np.concatenate([mu * b, np.full(k, 1.0 / k)])
        w = lsq_linear(system, rhs, bounds=(0.0, np.inf), method="bvls").x
        if np.abs(a @ w - b).max() < 1e-6:
            return idx, w / w.sum()
    raise RuntimeError(f"point {point} lies outside the hull of its nearby vertices")


def _joint_regressor(verts: np.ndarray, joints: np.ndarray) -> sparse.csc_matrix:
    """Per joint: convex weights over nearby vertices reproducing the joint."""
    rows, cols, vals = [], [], []
    for j, target in enumerate(joints):
        idx, w = _convex_weights(verts, target)
        nz = w > 1e-9
        rows += [j] * int(nz.sum())
        cols += idx[nz].tolist()
        vals += (w[nz] / w[nz].sum()).tolist()
    return sparse.csc_matrix((vals, (rows, cols)), shape=(N_JOINTS, len(verts)))


def _shaped_joints(params: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joints, bone ends and per-bone girth scale for proportion parameters."""
    (height, girth, leg, shoulder, hip, arm, torso, belly, head, limb) = params
    base = neutral_joints()
    tips = {k: np.asarray(v, float) for k, v in TIPS.items()}
    joints = np.zeros_like(base)
    for j in range(N_JOINTS):
        p = PARENTS[j]
        if p < 0:
            joints[j] = base[j]
            continue
        off = (base[j] - base[p]).copy()
        if j in (4, 5, 7, 8):
            off *= leg
        elif j in (1, 2):
            off[0] *= hip
        elif j in (3, 6, 9, 12):
            off[1] *= torso
        elif j in (13, 14, 16, 17):
            off[0] *= shoulder
        elif j in (18, 19, 20, 21):
            off *= arm
        elif j == 15:
            off *= head
        joints[j] = joints[p] + off
    new_tips = {}
    for j, tip in tips.items():
        off = tip - base[j]
        new_tips[j] = joints[j] + (off * head if j == 15 else off)
    joints *= height
    new_tips = {k: v * height for k, v in new_tips.items()}
    start, end = _bone_ends(joints, new_tips)
    radial = np.full(N_JOINTS, girth**0.5)
    radial[[0, 9]] = girth
    radial[[3, 6]] = girth * belly
    radial[[1, 2, 4, 5, 13, 14, 16, 17, 18, 19]] = girth**0.7 * limb
    radial[15] = head
    radial[[7, 8, 10, 11, 20, 21, 22, 23]] = 1.0
    return start, end, radial * height


def _rotation_between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector u to unit vector v."""
    axis = np.cross(u, v)
    s = np.linalg.norm(axis)
    c = float(u @ v)
    if s < 1e-12:
        return np.eye(3)
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * kx @ kx


def shaped_vertices(params: np.ndarray) -> np.ndarray:
    """The body's vertices for proportion parameters: a weighted blend of per-bone
    affine maps (move, rotate, stretch along the bone, scale across it)."""
    rig = _rig()
    v = rig.mesh.vertices
    start, end, radial = _shaped_joints(np.asarray(params, float))
    out = np.zeros_like(v)
    for j in range(N_JOINTS):
        w = rig.weights[:, j]
        nz = w > 0
        if not nz.any():
            continue
        a, b = rig.bone_start[j], rig.bone_end[j]
        u = (b - a) / np.linalg.norm(b - a)
        u2 = end[j] - start[j]
        stretch = np.linalg.norm(u2) / np.linalg.norm(b - a)
        u2 = u2 / np.linalg.norm(u2)
        m = _rotation_between(u, u2) @ (
            stretch * np.outer(u, u) + radial[j] * (np.eye(3) - np.outer(u, u))
        )
        out[nz] += w[nz, None] * (start[j] + (v[nz] - a) @ m.T)
    return out


def generate_smpl_model(gender: str) -> dict[str, object]:
    """The model of one gender as the official files lay it out (plain numpy)."""
    if gender not in GENDERS:
        raise ValueError(f"gender must be one of {GENDERS}, got {gender!r}")
    rig = _rig()
    params = np.asarray(GENDER_PARAMS[gender])
    v_template = shaped_vertices(params)
    shapedirs = np.zeros((len(v_template), 3, N_BETAS))
    for k in range(N_BETAS):
        step = np.zeros(len(SHAPE_PARAMS))
        step[k] = 0.5 * BETA_STEP[k]
        shapedirs[:, :, k] = shaped_vertices(params + step) - shaped_vertices(params - step)
    joints = rig.j_regressor @ v_template
    kintree = np.array([[ROOT_PARENT_CODE, *PARENTS[1:]], list(range(N_JOINTS))], dtype=np.uint32)
    return {
        "v_template": v_template,
        "f": rig.mesh.faces.astype(np.uint32),
        "shapedirs": shapedirs,
        "posedirs": _posedirs(v_template, rig.mesh.faces, joints, rig.weights),
        "J_regressor": rig.j_regressor.copy(),
        "J_regressor_prior": rig.j_regressor.copy(),
        "weights": rig.weights.copy(),
        "weights_prior": rig.weights.copy(),
        "kintree_table": kintree,
        "J": joints,
        "vert_sym_idxs": _mirror_indices(v_template),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


def _posedirs(
    verts: np.ndarray, faces: np.ndarray, joints: np.ndarray, weights: np.ndarray
) -> np.ndarray:
    """Corrective offsets: the skin round a bending joint bulges out a little.

    The offset is ``bulge * (1 - cos(angle))`` along the vertex normal, i.e. linear
    in the trace of (R - I), which is exactly what SMPL's pose features are.
    """
    normals = vertex_normals(verts, faces)
    out = np.zeros((len(verts), 3, N_POSE_BASIS))
    for j in range(1, N_JOINTS):
        d = np.linalg.norm(verts - joints[j], axis=1)
        radius = float(d.min()) + 0.02
        near = np.exp(-0.5 * (d / radius) ** 2)
        near[near < 0.05] = 0.0
        near *= weights[:, j] + weights[:, PARENTS[j]] > 0.05
        offset = _POSE_BULGE * radius * near[:, None] * normals
        for k in (0, 4, 8):  # the diagonal of (R - I): sum = trace(R) - 3 = -2 (1 - cos)
            out[:, :, 9 * (j - 1) + k] = -0.5 * offset
    return out


def _mirror_indices(verts: np.ndarray) -> np.ndarray:
    _, idx = cKDTree(verts).query(verts * (-1.0, 1.0, 1.0))
    return idx.astype(np.int64)


def h36m_regressor() -> np.ndarray:
    """(17, 6890) regressor of Human3.6M's 17 joints, built from the SMPL joints'.

    Order: pelvis, right hip, knee, ankle, left hip, knee, ankle, spine, thorax,
    nose, head top, left shoulder, elbow, wrist, right shoulder, elbow, wrist.
    """
    rig = _rig()
    reg = rig.j_regressor.toarray()
    verts = rig.mesh.vertices

    def around(point: np.ndarray) -> np.ndarray:
        idx, w = _convex_weights(verts, point)
        row = np.zeros(len(verts))
        row[idx] = w
        return row

    tip = np.asarray(TIPS[15])
    rows = [
        reg[0],
        reg[2],
        reg[5],
        reg[8],
        reg[1],
        reg[4],
        reg[7],
        0.5 * (reg[3] + reg[6]),
        0.5 * (reg[9] + reg[12]),
        around(np.array([0.0, 0.425, 0.09])),
        around(tip - (0.0, 0.03, 0.0)),
        reg[16],
        reg[18],
        reg[20],
        reg[17],
        reg[19],
        reg[21],
    ]
    return np.stack(rows)


def smpl_file_name(gender: str) -> str:
    return f"SMPL_{gender.upper()}.pkl"


H36M_REGRESSOR_FILE = "J_regressor_h36m.npy"


def write_smpl_models(out_dir: Path) -> dict[str, Path]:
    """Write SMPL_{NEUTRAL,MALE,FEMALE}.pkl and J_regressor_h36m.npy into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    for gender in GENDERS:
        path = out_dir / smpl_file_name(gender)
        tmp = path.with_suffix(".pkl.tmp")
        with tmp.open("wb") as fh:
            pickle.dump(generate_smpl_model(gender), fh, protocol=2)
        tmp.replace(path)
        paths[gender] = path
    h36m = out_dir / H36M_REGRESSOR_FILE
    np.save(h36m, h36m_regressor())
    paths["h36m"] = h36m
    return paths
