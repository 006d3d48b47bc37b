"""The ``varied`` blanket: per video, from its seed, a blanket of its own.

:func:`draw_blanket` draws, each uniform in its range (:data:`RANGES`):

- the size (width across the bed, length along it), from a throw to a double duvet;
- the upper edge, from the knees to below the shoulders: where the blanket's upper edge crosses
  the body's middle line, as a fraction of the start pose's extent along the bed's up
  axis from its lower end (the feet of a person standing or lying with the feet down);
- a rotation in the bed's plane about the blanket's centre (a diagonal blanket);
- an offset of the centre to one side (a foot or a hand left out);
- the drop height (the gap to the body's nearest point, towards the camera);
- a fabric of :data:`farm.contract.FABRICS` (unless the cloth settings name one).

Pure numpy, and a function of the seed and the start pose only: the same video draws
the same blanket on every attempt, and a render stage reads the simulation's draw from
its cloth track (its variants have seeds of their own). The draw has its own random
stream, apart from the colour's and the look's, so a varied blanket keeps the colour
and pattern its seed gives any other preset. The draw is recorded in ``meta.json``
(``result.blanket_draw``).
"""

from __future__ import annotations

import numpy as np

from farm.contract import BlanketDraw, BlanketPlacement, ClothSettings, FabricName
from farm.scene import geometry

#: The range each draw is uniform in. Width (across the bed) and length (along it),
#: metres: a towel (1.2 x 0.7) to a double duvet (2.2 x 2.2). The upper edge's height
#: on the body's middle line, a fraction of the body's extent from its lower end: ~0.2
#: is mid-shin, 0.28 the knees, 0.5 the hips, 0.72 the chest. The rotation in the bed's
#: plane, degrees; the offset of the blanket's centre to either side of the body's
#: middle, metres; the drop height: the gap between the blanket and the body's nearest
#: point, metres. Tuned on the full sample plus the bed (bench/bench_fidelity.py
#: --configs paper,varied --scenes full_bed, 12 videos): with the edge at 0.2-0.72 it
#: sat at or below the hips in most videos (the drape pulls it lower still), and hips,
#: pelvis and wrists were hidden in 0 % of the annotations; at 0.25-0.8, pelvis 5 %,
#: wrists 8 %; at 0.4-0.82 with lengths from 0.7 m and offsets to 0.45 m, pelvis 43 %,
#: hips 59-62 %, wrists 33-47 %, knees 85-96 %, ankles 86-90 %, the head 0 %.
RANGES: dict[str, tuple[float, float]] = {
    "width_m": (1.2, 2.2),
    "length_m": (0.7, 2.2),
    "upper_edge": (0.4, 0.82),
    "rotation_deg": (-30.0, 30.0),
    "offset_m": (-0.45, 0.45),
    "drop_m": (0.03, 0.25),
}
#: The fabrics, each as likely.
FABRIC_CHOICES: tuple[FabricName, ...] = ("sheet", "blanket", "duvet")
#: The draw's own random stream, keyed by the seed ("BLNK").
_DRAW_STREAM = 0x424C4E4B
#: BlanketPlacement's bounds on the centre's fractions.
_CENTRE_LIMIT = 1.5


def body_extent(vertices: np.ndarray, axes: geometry.BedAxes) -> tuple[float, float]:
    """The body's extent along the bed's right and up axes, metres."""
    c = axes.coords(vertices)
    ext = c.max(axis=0) - c.min(axis=0)
    return float(ext[0]), float(ext[1])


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


def draw_blanket(
    seed: int,
    base: BlanketPlacement,
    cloth: ClothSettings,
    extent_m: tuple[float, float],
) -> BlanketDraw:
    """The blanket of the video of ``seed`` on a body of ``extent_m`` (right, up; see
    :func:`body_extent`). ``base`` gives the start distance's units only: every field
    of the placement is drawn. ``cloth.fabric``, unless ``paper``, is kept (the draw still takes
    its number, so the other draws of a seed do not depend on it)."""
    rng = np.random.default_rng([seed, _DRAW_STREAM])
    width, length, upper_edge, rotation, offset, drop = (
        float(rng.uniform(*RANGES[key])) for key in RANGES
    )
    drawn_fabric = FABRIC_CHOICES[int(rng.integers(len(FABRIC_CHOICES)))]
    fabric = drawn_fabric if cloth.fabric == "paper" else cloth.fabric
    ext_right, ext_up = (max(e, 1e-6) for e in extent_m)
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
        offset_m=offset,
        body_extent_m=(float(extent_m[0]), float(extent_m[1])),
    )
