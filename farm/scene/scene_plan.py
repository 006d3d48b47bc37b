"""One job's scene as plain numbers: what the Blender job builds, before any bpy.

:func:`build_scene_plan` turns a :class:`~farm.contract.JobSpec` and its
:class:`~farm.scene.job_inputs.JobInputs` into a :class:`ScenePlan`: the camera, the bed
and blanket placement, gravity, the sun, the bodies' tracks, the blanket's colour and
the scene's frame numbering, and the blanket's look (:class:`Look`: plain fabric in the
default sun, or with ``SceneSettings.look = "varied"`` a fabric pattern and a sun of
their own per seed). It is pure numpy, so the whole positioning step can be
tested without Blender; :mod:`blender_jobs.job` only applies the plan (builds the scene,
settles the cloth, renders the frames), the way Kubric keeps a renderer-agnostic scene
in ``kubric.core`` and lets its Blender renderer copy it into bpy.

Scene frames: 1 is the blanket's start state, frames 2 .. S + 1 settle it on the body
held in its start pose, and scene frame ``S + 1 + k`` shows output frame ``k``. The plan
fixes the most settle frames the scene is built for (:attr:`ScenePlan.settle_cap`); S
itself is only known once the simulated blanket is at rest.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from farm.contract import BlanketDraw, BlanketPlacement, ClothSettings, JobSpec, SceneSettings
from farm.errors import DataError
from farm.scene import body_parts, geometry
from farm.scene.blanket_draw import body_extent, body_reach, draw_blanket
from farm.scene.body_parts import LimbsOnTop, limbs_on_top
from farm.scene.job_inputs import JobInputs, output_frame_count


# eq=False: the fields hold numpy arrays, whose == is elementwise, not a truth value.
@dataclass(frozen=True, eq=False)
class ScenePlan:
    """Everything the Blender job places in its scene, in the world of :class:`JobInputs`."""

    #: Source frame numbers of the output frames, in order (output frame k shows frames[k]).
    frames: tuple[int, ...]
    #: The first source frame left out by ``spec.frame_limit``; None when the track ends.
    limit_frame: int | None
    #: Frames the blanket settles for at least (the paper's 24) ...
    settle_min: int
    #: ... and at most: the bodies hold their start pose this long in the built scene.
    #: Only the Mesh Cache driver can go past ``settle_min``: it reads a file that can be
    #: rewritten (retimed) under a running simulation once the blanket is at rest.
    settle_cap: int
    #: The blanket's colour, uniform in RGB, drawn from the job's seed.
    color: tuple[float, float, float]
    camera: geometry.BlenderCamera
    axes: geometry.BedAxes
    #: (3,) m/s^2, perpendicular to the bed, away from the camera.
    gravity: np.ndarray
    #: (3,) unit vector towards the sun.
    sun_direction: np.ndarray
    sun_strength: float
    #: (4, 4) world matrix of the unit-centred bed cuboid, and its size (right, up, thickness).
    bed_matrix: np.ndarray
    bed_size_m: tuple[float, float, float]
    #: (4, 4) world matrix of the blanket plane (local +Z towards the camera).
    blanket_matrix: np.ndarray
    blanket: BlanketPlacement
    cloth: ClothSettings
    #: (V, 3) float64: the subject's body in the start pose (the settle frames' collider).
    first_body: np.ndarray
    #: (T, 3) triangles of every body mesh (the subject's and the other subjects').
    faces: np.ndarray
    #: (F, V, 3): the subject's body per output frame.
    body_track: np.ndarray
    #: One (F, V, 3) track per other subject held out in the render (none when
    #: ``SceneSettings.other_subjects`` is "none").
    other_tracks: tuple[np.ndarray, ...]
    #: The blanket's fabric pattern (:data:`PLAIN` unless the look is "varied").
    fabric: FabricPattern
    #: Factor on the grey world's fill light (1: Blender's default world).
    world_strength: float
    #: What a ``varied`` blanket drew (``blanket`` and ``cloth.fabric`` are its
    #: placement and fabric); None for a fixed preset.
    blanket_draw: BlanketDraw | None = None
    #: (4, 4) world matrix and size of the unit-centred floor cuboid under the bed (a
    #: varied blanket's drawn bed), None: no floor (the fixed presets' bed).
    floor_matrix: np.ndarray | None = None
    floor_size_m: tuple[float, float, float] | None = None
    #: The colliders of a body with limbs on top of the blanket (the draw's
    #: ``limbs_over``), held up while it drapes; None: the body is the collider.
    limbs: LimbsOnTop | None = None

    @property
    def n_out(self) -> int:
        """Output frames the video has at most."""
        return len(self.frames)

    @property
    def n_scene_frames(self) -> int:
        """Scene frames the timeline and the cloth's point cache are built for."""
        return self.settle_cap + self.n_out

    @staticmethod
    def scene_frame(k: int, settle_frames: int) -> int:
        """The scene frame of output frame ``k`` once the blanket settled ``settle_frames``."""
        return settle_frames + 1 + k


def blanket_color(seed: int) -> tuple[float, float, float]:
    """The video's colour, uniform in RGB, drawn from the job's seed."""
    r, g, b = np.random.default_rng(seed).uniform(0.0, 1.0, 3)
    return float(r), float(g), float(b)


# -- the look of a video: fabric pattern and light ----------------------------------------

FabricKind = Literal["plain", "stripes", "checks", "heather"]
#: The patterns a "varied" look draws from, each as likely: plain keeps some variants as
#: the paper's single-colour blanket; stripes and checks (gingham: two crossed stripe
#: sets, three tones) are the common woven patterns; heather is a fine two-tone mottle,
#: as of a knit or melange yarn.
FABRIC_KINDS: tuple[FabricKind, ...] = ("plain", "stripes", "checks", "heather")
#: Repeats per metre of the flat blanket: stripes and checks from a few broad bands to
#: fine ones (5 to 33 cm a repeat), heather as a yarn-sized mottle (1.5 to 4 cm).
STRIPES_PER_M = (3.0, 20.0)
CHECKS_PER_M = (3.0, 12.0)
HEATHER_PER_M = (25.0, 65.0)
#: The sun of a "varied" look: within this angle of the settings' direction, at least
#: this high above the bed plane on the camera's side (so the side the camera sees is
#: always lit: never a black blanket), at the settings' strength times a factor drawn in
#: this range; the grey world's fill likewise.
SUN_CONE_DEG = 30.0
SUN_MIN_ELEVATION_DEG = 15.0
SUN_STRENGTH_FACTOR = (0.6, 1.4)
WORLD_STRENGTH_FACTOR = (0.6, 1.8)
#: The look's own random stream, keyed by the seed: a draw apart from the colour's
#: ``default_rng(seed)``, so the colour of a seed is ``blanket_color(seed)`` with either look.
_LOOK_STREAM = 0x4C4F4F4B  # "LOOK"


@dataclass(frozen=True)
class FabricPattern:
    """A procedural pattern laid out in metres of the flat blanket and read through its
    UV map, so it is woven into the cloth: it folds, stretches and moves with it.

    The blanket's own colour (:attr:`ScenePlan.color`) is the ground; ``second_color``
    the pattern's other colour. ``per_m`` is repeats per metre, ``duty`` the share of a
    stripe repeat in the second colour, ``axis`` the blanket axis along which the
    stripes alternate (``width``: bands that run along the blanket's length).
    """

    kind: FabricKind = "plain"
    second_color: tuple[float, float, float] = (0.0, 0.0, 0.0)
    per_m: float = 0.0
    duty: float = 0.5
    axis: Literal["width", "length"] = "width"


#: The paper's blanket: one colour, no pattern.
PLAIN = FabricPattern()


@dataclass(frozen=True, eq=False)
class Look:
    """What a video's seed draws besides its colour: fabric and light."""

    fabric: FabricPattern
    #: (3,) unit vector towards the sun.
    sun_direction: np.ndarray
    sun_strength: float
    world_strength: float


def _second_color(rng: np.random.Generator, color: tuple[float, float, float]) -> tuple:
    """The pattern's other colour: half the time uniform in RGB like the ground (the
    paper's distribution), half a darker or lighter shade of the ground (tone on tone,
    as most patterned blankets are)."""
    c = np.asarray(color)
    if rng.uniform() < 0.5:
        out = rng.uniform(0.0, 1.0, 3)
    elif rng.uniform() < 0.5:
        out = c * rng.uniform(0.3, 0.65)
    else:
        out = c + (1.0 - c) * rng.uniform(0.35, 0.7)
    return tuple(float(x) for x in out)


def _log_uniform(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    """Scales are drawn evenly per octave: as many fine as broad patterns."""
    lo, hi = lo_hi
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def draw_fabric(rng: np.random.Generator, color: tuple[float, float, float]) -> FabricPattern:
    """One fabric pattern of :data:`FABRIC_KINDS`, its second colour and scale."""
    kind = FABRIC_KINDS[int(rng.integers(len(FABRIC_KINDS)))]
    if kind == "plain":
        return PLAIN
    second = _second_color(rng, color)
    if kind == "stripes":
        return FabricPattern(
            kind,
            second,
            per_m=_log_uniform(rng, STRIPES_PER_M),
            duty=float(rng.uniform(0.2, 0.6)),
            axis="width" if rng.uniform() < 0.5 else "length",
        )
    if kind == "checks":
        return FabricPattern(kind, second, per_m=_log_uniform(rng, CHECKS_PER_M), duty=0.5)
    return FabricPattern(kind, second, per_m=_log_uniform(rng, HEATHER_PER_M))


def elevation_deg(direction: np.ndarray, axes: geometry.BedAxes) -> float:
    """Degrees of ``direction`` above the bed plane, towards the camera (negative: below)."""
    d = np.asarray(direction, dtype=np.float64)
    s = float(d @ -axes.away) / float(np.linalg.norm(d))
    return float(np.rad2deg(np.arcsin(np.clip(s, -1.0, 1.0))))


def draw_sun(rng: np.random.Generator, axes: geometry.BedAxes, base: np.ndarray) -> np.ndarray:
    """A direction uniform over the spherical cap of :data:`SUN_CONE_DEG` around
    ``base``, redrawn while it is below :data:`SUN_MIN_ELEVATION_DEG` (or below ``base``
    itself where the settings put the sun lower than that): the sun never sets behind
    the bed, so the camera's side of the blanket is always in its light."""
    base = np.asarray(base, dtype=np.float64) / np.linalg.norm(base)
    frame = geometry.look_rotation(base)
    floor = min(SUN_MIN_ELEVATION_DEG, elevation_deg(base, axes)) - 1e-9
    cos_max = np.cos(np.deg2rad(SUN_CONE_DEG))
    for _ in range(64):
        cos_t = rng.uniform(cos_max, 1.0)
        phi = rng.uniform(0.0, 2.0 * np.pi)
        sin_t = np.sqrt(max(0.0, 1.0 - cos_t * cos_t))
        d = cos_t * base + sin_t * (np.cos(phi) * frame[:, 0] + np.sin(phi) * frame[:, 1])
        d /= np.linalg.norm(d)
        if elevation_deg(d, axes) >= floor:
            return d
    return base  # pragma: no cover - some 45 % or more of the cap is above the floor


def draw_look(seed: int, st: SceneSettings, axes: geometry.BedAxes) -> Look:
    """The look of the video of ``seed``: with ``st.look == "colour"`` the paper's
    (plain fabric in the settings' sun and Blender's grey world, the same for every
    seed); with "varied" a pattern and light of its own, from a random stream apart
    from the colour's, so the seed's colour is the same either way."""
    sun = geometry.sun_direction(axes, st.sun_elevation_deg)
    if st.look == "colour":
        return Look(PLAIN, sun, st.sun_strength, 1.0)
    # Fabric and light each have their own stream: a redrawn sun never shifts the pattern.
    fabric_rng = np.random.default_rng([seed, _LOOK_STREAM, 0])
    light_rng = np.random.default_rng([seed, _LOOK_STREAM, 1])
    return Look(
        fabric=draw_fabric(fabric_rng, blanket_color(seed)),
        sun_direction=draw_sun(light_rng, axes, sun),
        sun_strength=st.sun_strength * float(light_rng.uniform(*SUN_STRENGTH_FACTOR)),
        world_strength=float(light_rng.uniform(*WORLD_STRENGTH_FACTOR)),
    )


def check_inputs(spec: JobSpec, inputs: JobInputs, n_out: int, source: Path) -> None:
    """Refuse inputs that cannot make a video, naming what is wrong.

    Run before :func:`build_scene_plan`, which would otherwise fail on the same inputs
    with a less helpful error (a NaN body has no farthest vertex).
    """
    if n_out == 0:
        raise DataError(source, "frames", f"at least one frame from start frame {spec.start_frame}")
    if int(inputs.frames[0]) != spec.start_frame:
        raise DataError(
            source,
            "frames",
            f"the track to start at frame {spec.start_frame}",
            str(int(inputs.frames[0])),
        )
    v = inputs.vertices[:n_out]
    if not np.all(np.isfinite(v)):
        raise DataError(source, "vertices", "finite body vertices", "NaN or inf")
    others = inputs.others
    if others is not None and others.size and not np.all(np.isfinite(others[:, :n_out])):
        raise DataError(source, "others", "finite bodies of the other subjects", "NaN or inf")
    faces = inputs.faces
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= v.shape[1]:
        raise DataError(source, "faces", f"(T, 3) vertex indices below {v.shape[1]}")
    for k in range(n_out):
        path = Path(inputs.image_paths[k])
        if not path.is_file():
            raise DataError(path, None, f"the source image of frame {int(inputs.frames[k])}")


def build_scene_plan(
    spec: JobSpec,
    inputs: JobInputs,
    *,
    bed_axes: geometry.BedAxes | None = None,
    blanket_draw: BlanketDraw | None = None,
) -> ScenePlan:
    """The paper's positioning step for one job, from the first frame's body and camera.

    ``bed_axes``: axes fixed already, a render stage's from its simulation (its cloth
    track): the bed, gravity, the blanket and the sun are placed from them exactly as
    the simulation placed them, although the render plans fewer frames (the ones the
    track kept) and ``bed_clearance = "track"`` fits the axes to the planned frames.
    ``blanket_draw``: a varied blanket's draw fixed already, likewise from the track
    (a render variant has a seed of its own, but the simulation's blanket).

    Deterministic: the same spec and inputs give the same plan (the seed only draws the
    colour, with the "varied" look the fabric and light (:func:`draw_look`), and with
    the "varied" blanket its size, place and fabric (:func:`draw_blanket`)). The
    other subjects are held out in every frame, also where 3DPW marks their camera pose
    invalid: their body is then less exact, but a blanket drawn over a nearer person is
    the worse error (it showed on the demo's pair while the near subject's camera poses
    were invalid).
    """
    st = spec.scene
    cs = st.cloth
    n_out = output_frame_count(spec, inputs)
    can_retime = st.body_driver == "mesh_cache"
    settle_cap = max(cs.settle_frames, cs.settle_max_frames) if can_retime else cs.settle_frames
    track = inputs.vertices[:n_out]
    first_body = inputs.vertices[0].astype(np.float64)
    axes = bed_axes or geometry.bed_axes(
        first_body,
        inputs.cam_R[0],
        inputs.cam_t[0],
        reading=st.bed_axes,
        joints=inputs.joints[0],
        track=track if st.bed_clearance == "track" else None,
    )
    n_others = len(inputs.others) if st.other_subjects == "holdout" else 0
    look = draw_look(spec.seed, st, axes)
    placement, cloth, drawn = st.blanket, cs, blanket_draw
    if drawn is None and st.blanket.draw == "varied":
        drawn = draw_blanket(
            spec.seed,
            st.blanket,
            cs,
            body_extent(first_body, axes),
            limbs=inputs.vertex_joint is not None,
            behind=(
                ()
                if inputs.vertex_joint is None
                else body_parts.limbs_behind_body(inputs.vertex_joint, first_body, axes)
            ),
            reach_m=body_reach(first_body, track, axes, centred_on_body=st.bed_centre == "body"),
        )
    limbs = None
    settle_min = cs.settle_frames
    bed_size = st.bed_size_m
    floor_M, floor_size = None, None
    if drawn is not None:
        placement = drawn.placement
        if drawn.bed_size_m is not None:
            bed_size = (*drawn.bed_size_m, drawn.bed_height_m or st.bed_size_m[2])
        cloth = cs.model_copy(update={"fabric": drawn.fabric})
        if drawn.limbs_over:
            if inputs.vertex_joint is None:
                raise ValueError(
                    f"the blanket's draw puts {', '.join(drawn.limbs_over)} on top, but"
                    " the job's inputs do not tell the limbs' vertices (vertex_joint)"
                )
            try:
                limbs = limbs_on_top(
                    inputs.faces,
                    inputs.vertex_joint,
                    drawn.limbs_over,
                    first_body,
                    axes,
                    placement.start_distance_m,
                )
            except ValueError as exc:  # the body model's weights skin no vertex to an arm
                raise DataError(
                    spec.smpl_dir,
                    "weights",
                    f"skinning weights of the {inputs.gender} SMPL model with vertices on"
                    f" the joints of {', '.join(drawn.limbs_over)}",
                    str(exc),
                ) from exc
            # The blanket settles from when the limbs are down, with the room it has
            # without them.
            settle_min = max(settle_min, body_parts.DOWN_BY_FRAME + body_parts.SETTLE_AFTER_DOWN)
            settle_cap = settle_min + settle_cap - cs.settle_frames
    bed_M = geometry.bed_matrix(
        axes,
        st.bed_distance_m,
        bed_size[2],
        first_body if st.bed_centre == "body" else None,
    )
    if drawn is not None and drawn.bed_size_m is not None and drawn.bed_height_m is not None:
        floor_M, floor_size = geometry.floor_under(bed_M, axes, bed_size)
    return ScenePlan(
        frames=tuple(int(f) for f in inputs.frames[:n_out]),
        limit_frame=int(inputs.frames[n_out]) if n_out < inputs.n_frames else None,
        settle_min=settle_min,
        settle_cap=settle_cap,
        color=blanket_color(spec.seed),
        camera=geometry.blender_camera(
            inputs.K, inputs.width, inputs.height, spec.profile.resolution_scale
        ),
        axes=axes,
        gravity=geometry.gravity(axes, cs.gravity_m_s2),
        sun_direction=look.sun_direction,
        sun_strength=look.sun_strength,
        bed_matrix=bed_M,
        bed_size_m=bed_size,
        blanket_matrix=geometry.blanket_matrix(first_body, axes, placement),
        blanket=placement,
        cloth=cloth,
        first_body=first_body,
        faces=inputs.faces,
        body_track=track,
        other_tracks=tuple(inputs.others[i, :n_out] for i in range(n_others)),
        fabric=look.fabric,
        world_strength=look.world_strength,
        blanket_draw=drawn,
        floor_matrix=floor_M,
        floor_size_m=floor_size,
        limbs=limbs,
    )
