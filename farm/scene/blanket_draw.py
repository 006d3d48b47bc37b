"""The ``varied`` blanket: per video, from its seed, a blanket of its own.

:func:`draw_blanket` draws, each uniform in its range (:data:`RANGES`):

- the width across the bed, from a throw to a double duvet;
- the upper edge, from the knees to below the shoulders: where the blanket's upper edge crosses
  the body's middle line, as a fraction of the start pose's extent along the bed's up
  axis from its lower end (the feet of a person standing or lying with the feet down);
- the lower edge, from past the feet to above the knees, in the same units: the
  length follows from the two edges (:func:`length_for_edges`), so a blanket pulled
  up to the chest may leave the feet or the lower legs out;
- a rotation in the bed's plane about the blanket's centre (a diagonal blanket);
- an offset of the centre to one side (a foot or a hand left out);
- the drop height (the gap to the body's nearest point, towards the camera);
- a fabric of :data:`farm.contract.FABRICS` (unless the cloth settings name one);
- the arms lying on top of the blanket rather than under it (:data:`ARM_ON_TOP_CHANCE`
  each), as patients lie (:mod:`farm.scene.body_parts`);
- the bed's width and length (:data:`BED_RANGES`), at least what the body covers over
  the video, and its height above the floor (:data:`BED_HEIGHT_RANGE_M`): a blanket
  larger than its bed hangs over the edges, down to the floor.

Pure numpy, and a function of the seed and the start pose only: the same video draws
the same blanket on every attempt, and a render stage reads the simulation's draw from
its cloth track (its variants have seeds of their own). The draw has its own random
stream, apart from the colour's and the look's, so a varied blanket keeps the colour
and pattern its seed gives any other preset. The draw is recorded in ``meta.json``
(``result.blanket_draw``).
"""

from __future__ import annotations

import numpy as np

from farm.contract import BlanketDraw, BlanketPlacement, ClothSettings, FabricName, LimbName
from farm.scene import geometry

#: The range each draw is uniform in. Width (across the bed), metres: a throw's 1.2 to
#: a double duvet's 2.2. The two edges' heights on the body's middle line, fractions
#: of the body's extent from its lower end: ~0.05 is the ankles, 0.2 mid-shin, 0.28 the
#: knees, 0.5 the hips, 0.72 the chest; below 0 the lower edge lies past the feet (they
#: are covered), above the ankles it leaves the feet out, above 0.3 the lower legs. The
#: rotation in the bed's plane, degrees; the offset of the blanket's centre to either
#: side of the body's middle, metres; the drop height: the gap between the blanket and
#: the body's nearest point, metres. Tuned on the full sample plus the bed
#: (bench/bench_fidelity.py --configs paper,varied --scenes full_bed, 12 videos): with
#: the upper edge at 0.2-0.72 it sat at or below the hips in most videos (the drape
#: pulls it lower still), and hips, pelvis and wrists were hidden in 0 % of the
#: annotations; at 0.4-0.82, pelvis 43 %, hips 59-62 %, wrists 33-47 %, but with the
#: length drawn (0.7-2.2 m) rather than the lower edge, the legs were covered in
#: nearly every frame (knees 85-96 %, ankles 86-90 %) and 22 distinct sets of occluded
#: joints against the paper preset's 19. With the lower edge drawn (-0.35 to 0.45) and
#: lengths from 0.6 m: pelvis 41 %, hips 64-67 %, wrists 36-42 %, knees 90-96 %,
#: ankles 68-70 %, feet out in over half the videos, the head 0 %, 33 distinct sets
#: against 19; on the same sample's 7 whole videos (714 annotations each), pelvis 36 %,
#: hips 56-68 %, wrists 40-51 %, knees 91-93 %, ankles 48-50 %, 69 sets against 58
#: (over a hundred frames, the paper preset's walkers' legs alone make many). With the
#: arms on top too (:data:`ARM_ON_TOP_CHANCE`), on the full sample plus both bed
#: scenes (22 videos of 12 frames, 258 annotations each): the upper edge at 0.4-0.82 left
#: the left knee hidden in 97 %; at 0.25-0.82 (from the shins, as the issue asks) knees
#: 81-84 % but the right wrist 14 % and 35 distinct sets; at 0.3-0.86 (the shins to the
#: shoulders), pelvis 34 %, hips 39-40 %, wrists 21-24 %, knees 81-89 %, ankles 63-76 %,
#: the head 5 % (a blanket pulled up to the chin, seen from the foot of the bed), 37 sets
#: against the paper preset's 26; on the drawn bed with its floor (:data:`BED_RANGES`),
#: the same shares within 2 points, the head 3 %, 40 sets.
RANGES: dict[str, tuple[float, float]] = {
    "width_m": (1.2, 2.2),
    "upper_edge": (0.3, 0.86),
    "lower_edge": (-0.35, 0.45),
    "rotation_deg": (-30.0, 30.0),
    "offset_m": (-0.45, 0.45),
    "drop_m": (0.03, 0.25),
}
#: The blanket's length follows from its two edges (:func:`length_for_edges`), kept
#: within a towel's (0.7 m) and a double duvet's (2.2 m).
LENGTH_RANGE_M = (0.6, 2.2)
#: The fabrics, each as likely.
FABRIC_CHOICES: tuple[FabricName, ...] = ("sheet", "blanket", "duvet")
#: How likely each arm is to lie on top of the blanket. Only arms: a leg laid on top
#: (tried: the same held-up collider for the hip, knee, ankle and foot) pinches the
#: cloth between the thighs, and on the bed scene none of three such blankets came to
#: rest (the 100-frame cap hit at 0.6-1.5 m/s, the cloth crumpled). The limbs are
#: drawn after every other field, so those keep the values they had before.
ARM_ON_TOP_CHANCE = 0.35
#: The bed the blanket lies on, each uniform in its range (metres): its width, from a
#: hospital bed's 0.9 m to a wide single's 1.05 m (the beds of the epilepsy monitoring
#: units and sleep labs the paper is for), and its length, from 1.95 m to 2.2 m. A
#: blanket wider or longer than its bed hangs over the bed's edges, as on a real bed:
#: on the 3 m bed of the fixed presets, a 2 m blanket lay flat on air past the sample's
#: 0.95 m mattress, and so it did on a drawn double bed (up to 1.6 m, tried). Drawn
#: after the arms, so every other field keeps its value.
BED_RANGES: dict[str, tuple[float, float]] = {
    "bed_width_m": (0.9, 1.05),
    "bed_length_m": (1.95, 2.2),
}
#: How high the mattress's top is above the floor, metres (a divan's to a hospital
#: bed's at its working height): a blanket hanging over the edge lies on the floor
#: past that, where on a bed without one it hung on through it.
BED_HEIGHT_RANGE_M = (0.45, 0.65)
#: The bed reaches this far past the farthest the body reaches over the video, on
#: every side: a walker or a patient who rolls keeps the bed under them.
BED_MARGIN_M = 0.1
#: The draw's own random stream, keyed by the seed ("BLNK").
_DRAW_STREAM = 0x424C4E4B
#: BlanketPlacement's bounds on the centre's fractions.
_CENTRE_LIMIT = 1.5


def body_extent(vertices: np.ndarray, axes: geometry.BedAxes) -> tuple[float, float]:
    """The body's extent along the bed's right and up axes, metres."""
    c = axes.coords(vertices)
    ext = c.max(axis=0) - c.min(axis=0)
    return float(ext[0]), float(ext[1])


def body_reach(
    first_body: np.ndarray,
    track: np.ndarray,
    axes: geometry.BedAxes,
    *,
    centred_on_body: bool = True,
) -> tuple[float, float]:
    """How far (metres) the start pose and every body of ``track`` (F, V, 3) reach from
    the bed's centre along its right and up axes: the middle of the start pose's extent
    (``SceneSettings.bed_centre = "body"``), else the farthest vertex (the axes' origin)."""
    c0 = axes.coords(first_body)
    mid = (c0.min(axis=0) + c0.max(axis=0)) / 2.0 if centred_on_body else np.zeros(3)
    pts = np.concatenate([c0, axes.coords(np.asarray(track, dtype=np.float64).reshape(-1, 3))])
    reach = np.abs(pts - mid).max(axis=0)
    return float(reach[0]), float(reach[1])


def centre_for_edge(
    upper_edge: float, length_m: float, rotation_deg: float, offset_m: float, extent_up: float
) -> float:
    """The blanket centre's offset along ``up`` from the body's middle (metres) that
    puts its upper edge at ``upper_edge`` on the body's middle line.

    In the bed's (right, up) plane, centred on the body, the blanket of centre
    ``(offset, c)`` rotated by ``t`` has its upper edge through ``(offset, c) + L/2 (-sin
    t, cos t)`` along ``(cos t, sin t)``; it crosses ``right = 0`` at ``up = c + L/2 cos t
    + tan t (L/2 sin t - offset)``.
    """
    t = np.deg2rad(rotation_deg)
    half = length_m / 2.0
    edge_up = (upper_edge - 0.5) * extent_up
    return float(edge_up - half * np.cos(t) - np.tan(t) * (half * np.sin(t) - offset_m))


def length_for_edges(
    upper_edge: float, lower_edge: float, rotation_deg: float, extent_up: float
) -> float:
    """The length (metres) of a blanket rotated by ``rotation_deg`` whose edges cross
    the body's middle line at ``upper_edge`` and ``lower_edge`` (fractions of
    ``extent_up``), within :data:`LENGTH_RANGE_M`.

    Two parallel edges ``L`` apart, at an angle ``t`` to the bed's right axis, cross a
    line along ``up`` ``L / cos t`` apart (:func:`centre_for_edge`'s crossings).
    """
    span = (upper_edge - lower_edge) * extent_up * np.cos(np.deg2rad(rotation_deg))
    return float(np.clip(span, *LENGTH_RANGE_M))


def draw_limbs(rng: np.random.Generator) -> tuple[LimbName, ...]:
    """The arms on top of the blanket, each with :data:`ARM_ON_TOP_CHANCE`."""
    on_top = rng.uniform(size=2) < ARM_ON_TOP_CHANCE
    return tuple(
        limb
        for limb, out in zip(("left_arm", "right_arm"), on_top, strict=True)
        if out  # type: ignore[misc]
    )


def draw_blanket(
    seed: int,
    base: BlanketPlacement,
    cloth: ClothSettings,
    extent_m: tuple[float, float],
    *,
    limbs: bool = True,
    behind: tuple[LimbName, ...] = (),
    reach_m: tuple[float, float] | None = None,
) -> BlanketDraw:
    """The blanket of the video of ``seed`` on a body of ``extent_m`` (right, up; see
    :func:`body_extent`). ``base`` gives the start distance's units only: every field
    of the placement is drawn. ``cloth.fabric``, unless ``paper``, is kept (the draw still takes
    its number, so the other draws of a seed do not depend on it). ``limbs=False``: no
    limb lies on top (a body whose limbs are not known; the numbers are still taken).
    ``behind``: limbs the rest of the body hides from the camera
    (:func:`farm.scene.body_parts.limbs_behind_body`), left under the blanket where drawn
    on top (``limbs_behind``).
    ``reach_m``: how far the body reaches from its start pose's middle over the video
    (:func:`body_reach`); the bed covers it with :data:`BED_MARGIN_M` to spare (None:
    the start pose's half extent)."""
    rng = np.random.default_rng([seed, _DRAW_STREAM])
    width, upper_edge, lower_edge, rotation, offset, drop = (
        float(rng.uniform(*RANGES[key])) for key in RANGES
    )
    drawn_fabric = FABRIC_CHOICES[int(rng.integers(len(FABRIC_CHOICES)))]
    fabric = drawn_fabric if cloth.fabric == "paper" else cloth.fabric
    drawn_limbs = draw_limbs(rng)  # the numbers are taken either way
    if not limbs:
        drawn_limbs = ()
    limbs_over = tuple(limb for limb in drawn_limbs if limb not in behind)
    limbs_behind = tuple(limb for limb in drawn_limbs if limb in behind)
    drawn_bed = [float(rng.uniform(*BED_RANGES[key])) for key in BED_RANGES]
    bed_height = float(rng.uniform(*BED_HEIGHT_RANGE_M))
    reach = reach_m if reach_m is not None else (extent_m[0] / 2.0, extent_m[1] / 2.0)
    bed_size = tuple(
        max(size, 2.0 * (r + BED_MARGIN_M)) for size, r in zip(drawn_bed, reach, strict=True)
    )
    ext_right, ext_up = (max(e, 1e-6) for e in extent_m)
    length = length_for_edges(upper_edge, lower_edge, rotation, ext_up)
    # The lower edge the blanket has: the drawn one unless the length was bounded (a
    # towel's is longer than a short span, a duvet's shorter than a long one, and an
    # edge drawn above the upper one gets a towel's length below it).
    lower_edge = upper_edge - length / (np.cos(np.deg2rad(rotation)) * ext_up)
    centre_up = centre_for_edge(upper_edge, length, rotation, offset, ext_up)
    placement = base.model_copy(
        update={
            "width_m": width,
            "length_m": length,
            "center_up": float(np.clip(centre_up / ext_up, -_CENTRE_LIMIT, _CENTRE_LIMIT)),
            "center_right": float(np.clip(offset / ext_right, -_CENTRE_LIMIT, _CENTRE_LIMIT)),
            "rotation_deg": rotation,
            "start_distance_m": drop,
            "draw": "fixed",
        }
    )
    return BlanketDraw(
        placement=BlanketPlacement.model_validate(placement.model_dump()),
        fabric=fabric,
        upper_edge=upper_edge,
        lower_edge=lower_edge,
        offset_m=offset,
        limbs_over=limbs_over,
        limbs_behind=limbs_behind,
        body_extent_m=(float(extent_m[0]), float(extent_m[1])),
        bed_size_m=(float(bed_size[0]), float(bed_size[1])),
        bed_height_m=bed_height,
        body_reach_m=(float(reach[0]), float(reach[1])),
    )
