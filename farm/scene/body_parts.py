"""Limbs on top of the blanket: which vertices they are, and how the blanket gets under them.

A patient in bed often has an arm on top of the blanket rather than under it. The
``varied`` blanket draws which limbs lie on top (``BlanketDraw.limbs_over``,
:func:`farm.scene.blanket_draw.draw_blanket`). A blanket dropped on a body lies over
every limb, so the simulation does what a person does: the limbs are held up, clear
of the blanket, while it falls onto the rest of the body and the bed, and then laid
down onto it (:func:`lift_factor`), pressing it down under them. They are colliders
all the while; only their collider moves (:class:`LimbsOnTop`), and the render holds
out the whole body as ever, so the limbs show in front of the blanket and their
joints are labelled visible.

A vertex belongs to the limb of its largest skinning weight (SMPL's ``weights``,
carried per job as :attr:`farm.scene.job_inputs.JobInputs.vertex_joint`): the upper
arm is skinned to the shoulder joint, so a limb starts where the body model's own
bending does. Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from farm.contract import LimbName
from farm.scene.geometry import BedAxes

#: The SMPL joints (indices of ``farm.dataset.smpl_layout.JOINT_NAMES``) whose skinned
#: vertices make each limb: the bones from the shoulder outwards.
LIMB_JOINTS: dict[LimbName, tuple[int, ...]] = {
    "left_arm": (16, 18, 20, 22),  # shoulder, elbow, wrist, hand
    "right_arm": (17, 19, 21, 23),
}
#: Scene frames (from 1) the limbs are held up while the blanket falls and drapes: a
#: drop of 0.25 m takes 7 frames at 30 fps, the drape settles in ~15 more.
HOLD_UNTIL_FRAME = 20
#: The scene frame they are down by (eased in between: at most ~0.05 m per frame for a
#: lift of 0.5 m, slow enough for the cloth's collision to keep up).
DOWN_BY_FRAME = 44
#: Frames the cloth settles at least once the limbs are down.
SETTLE_AFTER_DOWN = 8
#: How far above the blanket's start plane a held-up limb's lowest point is, metres.
CLEARANCE_M = 0.05
#: A limb is behind the rest of the body, seen from the camera, where at least this
#: share of its vertices has another body vertex in front of it (in the same cell of
#: :data:`HIDDEN_CELL_M` across the bed's plane, :data:`HIDDEN_DEPTH_M` nearer the
#: camera): the far arm of a person seen from the side. Such an arm cannot lie on top
#: of a blanket on the body's front, and laying it down from in front of the blanket
#: would sweep it back through the blanket and the torso.
HIDDEN_SHARE = 0.5
HIDDEN_CELL_M = 0.04
HIDDEN_DEPTH_M = 0.03


def vertex_joints(weights: np.ndarray) -> np.ndarray:
    """(V,) int8: each vertex's joint of largest skinning weight (``weights``: (V, 24))."""
    w = np.asarray(weights)
    if w.ndim != 2 or w.shape[1] != 24:
        raise ValueError(f"skinning weights of shape {w.shape}, expected (V, 24)")
    return np.argmax(w, axis=1).astype(np.int8)


def limb_vertices(vertex_joint: np.ndarray, limbs: tuple[LimbName, ...]) -> np.ndarray:
    """(V,) bool: the vertices of ``limbs``."""
    joints = [j for limb in limbs for j in LIMB_JOINTS[limb]]
    return np.isin(np.asarray(vertex_joint), joints)


def limbs_behind_body(
    vertex_joint: np.ndarray, first_body: np.ndarray, axes: BedAxes
) -> tuple[LimbName, ...]:
    """The limbs of :data:`LIMB_JOINTS` that the rest of the body hides from the camera
    in the start pose (:data:`HIDDEN_SHARE`): every other vertex is binned into cells
    across the bed's plane, each keeping its nearest depth along ``away``."""
    c = axes.coords(first_body)
    cells = np.floor(c[:, :2] / HIDDEN_CELL_M).astype(np.int64)
    keys, inverse = np.unique(cells, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    out: list[LimbName] = []
    for limb in LIMB_JOINTS:
        mine = limb_vertices(vertex_joint, (limb,))
        if not mine.any():
            continue
        nearest = np.full(len(keys), np.inf)
        np.minimum.at(nearest, inverse[~mine], c[~mine, 2])
        behind = nearest[inverse[mine]] < c[mine, 2] - HIDDEN_DEPTH_M
        if behind.mean() >= HIDDEN_SHARE:
            out.append(limb)
    return tuple(out)


def lift_factor(scene_frame: int | np.ndarray) -> np.ndarray:
    """How far up the limbs are at ``scene_frame`` (from 1): 1 until
    :data:`HOLD_UNTIL_FRAME`, eased (smoothstep) to 0 at :data:`DOWN_BY_FRAME`."""
    f = np.asarray(scene_frame, dtype=np.float64)
    x = np.clip((f - HOLD_UNTIL_FRAME) / (DOWN_BY_FRAME - HOLD_UNTIL_FRAME), 0.0, 1.0)
    return 1.0 - x * x * (3.0 - 2.0 * x)


@dataclass(frozen=True)
class LimbsOnTop:
    """The colliders of a body with ``limbs`` on top of the blanket.

    ``torso_faces`` (every triangle with no vertex of the limbs) follow the body;
    ``limb_faces`` (every triangle all of whose vertices are the limbs') follow the
    body too but for ``lift``, added while the blanket drapes (:meth:`timeline`). The
    triangles between the two (a ring at the shoulder) collide with
    nothing: while the limbs are up they would be a wall the blanket lands on.
    """

    limbs: tuple[LimbName, ...]
    vertices: np.ndarray  # (V,) bool: the limbs' vertices
    torso_faces: np.ndarray  # (T1, 3)
    limb_faces: np.ndarray  # (T2, 3)
    lift: np.ndarray  # (3,) metres: the held-up limbs' offset, towards the camera

    def timeline(self, body_timeline: np.ndarray) -> np.ndarray:
        """The limbs' collider per scene frame (row ``i`` is scene frame ``i + 1``):
        ``body_timeline`` with the limbs' vertices lifted by :func:`lift_factor`."""
        rows = np.arange(1, len(body_timeline) + 1)
        out = np.array(body_timeline, dtype=np.float32, copy=True)
        shift = lift_factor(rows)[:, None] * self.lift[None, :]  # (N, 3)
        out[:, self.vertices] += shift[:, None, :].astype(np.float32)
        return out


def limbs_on_top(
    faces: np.ndarray,
    vertex_joint: np.ndarray,
    limbs: tuple[LimbName, ...],
    first_body: np.ndarray,
    axes: BedAxes,
    start_distance_m: float,
) -> LimbsOnTop:
    """The colliders for ``limbs`` on top of a blanket that starts ``start_distance_m``
    in front of ``first_body``'s nearest point (``geometry.blanket_matrix``): held up,
    the limbs' farthest point is :data:`CLEARANCE_M` nearer the camera than that."""
    faces = np.asarray(faces)
    mask = limb_vertices(vertex_joint, limbs)
    if not mask.any():
        raise ValueError(f"no vertex is skinned to the limbs {', '.join(limbs)}")
    on_limb = mask[faces]
    away = axes.coords(first_body)[:, 2]
    plane = float(away.min()) - start_distance_m
    lift = float(away[mask].max()) - plane + CLEARANCE_M
    return LimbsOnTop(
        limbs=limbs,
        vertices=mask,
        torso_faces=faces[~on_limb.any(axis=1)],
        limb_faces=faces[on_limb.all(axis=1)],
        lift=-np.asarray(axes.away, dtype=np.float64) * lift,
    )
