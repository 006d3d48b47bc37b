"""Scene geometry of one job in plain numpy: camera, bed, blanket, gravity, cloth checks.

Everything the paper's positioning step computes lives here so it can be tested
without Blender; :mod:`blender_jobs` only copies these numbers into bpy. Conventions:

- World coordinates are those of :class:`farm.scene.job_inputs.JobInputs`: the subject's
  root is at the origin and cameras are world-to-camera ``x_cam = R X + t`` in OpenCV
  axes (x right, y down, z forward). Blender's world is used as is (no axis swap):
  only gravity gives it a "down", and gravity is set explicitly from the bed.
- Pixel coordinates follow OpenCV: the centre of the top-left pixel is (0, 0), so the
  image spans [-0.5, W - 0.5] in u. Blender measures from the image's left/bottom
  edge; the half-pixel difference is handled in :func:`blender_camera`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree

from farm.contract import BlanketPlacement

#: Blender camera axes expressed in OpenCV camera axes (y and z flip).
CV_TO_BLENDER_CAMERA = np.diag([1.0, -1.0, -1.0])

#: Sensor size on the fitted side; any value works, the lens is scaled to match.
SENSOR_MM = 36.0


@dataclass(frozen=True)
class BlenderCamera:
    """Blender camera data and render resolution that reproduce a pinhole K."""

    lens_mm: float
    sensor_width_mm: float
    sensor_height_mm: float
    sensor_fit: Literal["HORIZONTAL", "VERTICAL"]
    shift_x: float
    shift_y: float
    resolution_x: int
    resolution_y: int
    pixel_aspect_x: float
    pixel_aspect_y: float
    K: np.ndarray  # (3, 3) intrinsics at the render resolution


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of the same camera for an image resized by (sx, sy), pixel-centre convention.

    A pixel edge at ``u + 0.5`` scales with the image, so ``cx' = (cx + 0.5) sx - 0.5``.
    """
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[0, 0] *= sx
    K2[0, 1] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K2


def render_resolution(width: int, height: int, scale: float) -> tuple[int, int]:
    """Render size for a source image scaled by ``scale`` (at least one pixel)."""
    return max(1, round(width * scale)), max(1, round(height * scale))


def blender_camera(K: np.ndarray, width: int, height: int, scale: float = 1.0) -> BlenderCamera:
    """Blender lens, sensor, shift and pixel aspect that render exactly like ``K``.

    Blender maps a view-plane offset to pixels through one "view factor": the
    resolution along the fitted sensor side (``sensor_fit``), in units of x pixels.
    With pixel aspect ``ycor = aspect_y / aspect_x`` a y pixel is ``ycor`` x-pixels
    tall, so ``fy = fx / ycor``: non-square focal lengths become a pixel aspect. The
    principal point becomes a lens shift in view-factor units (Blender's y axis is up,
    OpenCV's v axis is down, hence the opposite signs).
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"K must be a finite 3x3 matrix, got shape {K.shape}")
    fx, fy = float(K[0, 0]), float(K[1, 1])
    if fx <= 0 or fy <= 0:
        raise ValueError(f"K must have positive focal lengths, got fx={fx}, fy={fy}")
    if abs(K[0, 1]) > 1e-9 * fx:
        raise ValueError(f"K has skew {K[0, 1]}; Blender cameras cannot represent skew")
    res_x, res_y = render_resolution(width, height, scale)
    Ks = scale_intrinsics(K, res_x / width, res_y / height)
    fx, fy, cx, cy = Ks[0, 0], Ks[1, 1], Ks[0, 2], Ks[1, 2]
    ycor = fx / fy
    # Blender requires both aspects >= 1.
    asp_x, asp_y = (1.0, ycor) if ycor >= 1.0 else (1.0 / ycor, 1.0)
    horizontal = res_x * asp_x >= res_y * asp_y
    if horizontal:
        viewfac = float(res_x)
        lens = fx * SENSOR_MM / viewfac
        sensor_w, sensor_h = SENSOR_MM, SENSOR_MM * res_y * ycor / res_x
    else:
        viewfac = ycor * res_y
        lens = fx * SENSOR_MM / viewfac
        sensor_w, sensor_h = SENSOR_MM * res_x / viewfac, SENSOR_MM
    # Optical axis at Blender pixel (res_x / 2 - shift_x viewfac) from the left edge,
    # and at (res_y / 2 - shift_y viewfac / ycor) rows from the bottom edge.
    shift_x = (res_x / 2.0 - (cx + 0.5)) / viewfac
    shift_y = ((cy + 0.5) - res_y / 2.0) * ycor / viewfac
    return BlenderCamera(
        lens_mm=float(lens),
        sensor_width_mm=float(sensor_w),
        sensor_height_mm=float(sensor_h),
        sensor_fit="HORIZONTAL" if horizontal else "VERTICAL",
        shift_x=float(shift_x),
        shift_y=float(shift_y),
        resolution_x=res_x,
        resolution_y=res_y,
        pixel_aspect_x=float(asp_x),
        pixel_aspect_y=float(asp_y),
        K=Ks,
    )


def camera_center(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """World position of a camera with world-to-camera pose (R, t)."""
    return -np.asarray(R).T @ np.asarray(t)


def camera_to_world_blender(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Blender camera object matrix (4x4) for an OpenCV world-to-camera pose.

    Blender cameras look down their local -Z with +Y up: the rotation is
    ``R^T diag(1, -1, -1)`` and the location is the camera centre ``-R^T t``.
    """
    R = np.asarray(R, dtype=np.float64)
    M = np.eye(4)
    M[:3, :3] = R.T @ CV_TO_BLENDER_CAMERA
    M[:3, 3] = camera_center(R, t)
    return M


def world_to_pixels(
    points: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) and camera depths (N,) of world points."""
    cam = np.asarray(points, dtype=np.float64) @ np.asarray(R).T + np.asarray(t)
    depth = cam[:, 2]
    uvw = cam @ np.asarray(K).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, depth


@dataclass(frozen=True)
class BedAxes:
    """The paper's axes at the vertex farthest from the camera.

    ``away`` points from the camera's side into the bed (gravity's direction), ``up``
    is the body's or the camera's up direction made orthogonal to ``away``, ``right =
    away x up`` (so right, up, -away is right-handed and -away, the bed's top side,
    faces the camera). ``depth_m`` is how far behind ``origin`` (along ``away``) the
    body reaches over the frames it was fitted to: the bed goes behind that.
    """

    origin: np.ndarray  # (3,) the farthest vertex
    away: np.ndarray
    up: np.ndarray
    right: np.ndarray
    depth_m: float = 0.0

    @property
    def rotation(self) -> np.ndarray:
        """Columns right, up, -away: a plane's local +Z faces the camera."""
        return np.column_stack([self.right, self.up, -self.away])

    def coords(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) coordinates along right, up, away, relative to the origin."""
        d = np.asarray(points, dtype=np.float64) - self.origin
        return np.column_stack([d @ self.right, d @ self.up, d @ self.away])


#: How the paper's "one axis pointing directly away from the camera and another
#: straight up from the camera's perspective" is read (``SceneSettings.bed_axes``).
BedReading = Literal["camera_ray", "camera_axes", "body_axis"]

#: SMPL joints that give a body's long axis: the two ankles and the head.
_ANKLES, _HEAD = (7, 8), 15


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if n < 1e-9:
        raise ValueError("a direction of zero length")
    return v / n


def body_long_axis(joints: np.ndarray) -> np.ndarray:
    """Unit vector from the midpoint of the ankles to the head (SMPL joints)."""
    j = np.asarray(joints, dtype=np.float64)
    return _unit(j[_HEAD] - j[list(_ANKLES)].mean(axis=0))


def bed_axes(
    vertices: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    *,
    reading: BedReading = "camera_ray",
    joints: np.ndarray | None = None,
    track: np.ndarray | None = None,
) -> BedAxes:
    """Axes of the paper's positioning step, from the first frame's body and camera.

    - ``camera_ray``: ``away`` is the ray from the camera centre through the vertex
      farthest from it, ``up`` the camera's up made orthogonal to it (a literal reading;
      a standing body is tilted 18-25 degrees against such a bed).
    - ``camera_axes``: ``away`` is the camera's forward axis, ``up`` its up axis: the bed
      is parallel to the image plane, as a bed filmed from straight above.
    - ``body_axis``: ``up`` is the body's long axis (ankles to head, needs ``joints``),
      ``away`` the camera's forward axis made orthogonal to it: the bed is parallel to
      the body, so gravity has no component along the body when the camera looks down
      or up at it (a departure from the paper, which never had to say).

    Except for ``camera_ray`` (the distance from the camera), "farthest" is the depth
    along ``away``, so no vertex lies behind the origin. ``track`` (F, V, 3): the bodies
    of every output frame; ``depth_m`` is then how far behind the origin any of them
    reaches, so a bed placed behind it is never cut by a limb later in the video.
    """
    v = np.asarray(vertices, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    c = camera_center(R, t)
    cam_up = -R[1]  # OpenCV y is down
    forward = R[2]
    if reading == "camera_ray":
        far = v[int(np.argmax(np.linalg.norm(v - c, axis=1)))]
        away = _unit(far - c)
        up_ref = cam_up
    elif reading == "camera_axes":
        away = _unit(forward)
        up_ref = cam_up
    elif reading == "body_axis":
        if joints is None:
            raise ValueError("the body_axis reading needs the body's joints")
        up_ref = body_long_axis(joints)
        if up_ref @ cam_up < 0:  # a body upside down in the image keeps the camera's up
            up_ref = -up_ref
        away = forward - (forward @ up_ref) * up_ref
        if np.linalg.norm(away) < 1e-6:
            raise ValueError("the camera looks straight along the body's long axis")
        away = _unit(away)
    else:
        raise ValueError(f"unknown bed axes reading {reading!r}")
    up = up_ref - (up_ref @ away) * away
    if np.linalg.norm(up) < 1e-6:
        raise ValueError("the camera looks straight along its own up axis")
    up = _unit(up)
    if reading != "camera_ray":
        far = v[int(np.argmax(v @ away))]
    right = np.cross(away, up)
    depth = 0.0
    if track is not None:
        tr = np.asarray(track, dtype=np.float64).reshape(-1, 3)
        depth = max(0.0, float((tr @ away).max() - far @ away))
    return BedAxes(origin=far, away=away, up=up, right=right, depth_m=depth)


def _matrix(rotation: np.ndarray, location: np.ndarray) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = rotation
    M[:3, 3] = location
    return M


def bed_matrix(
    axes: BedAxes, distance_m: float, thickness_m: float, vertices: np.ndarray | None = None
) -> np.ndarray:
    """World matrix of a unit-centred cuboid bed whose front face is ``distance_m``
    behind the farthest vertex, or behind the deepest point the body reaches over its
    track (``axes.depth_m``), whichever is farther; scale by the bed size separately.

    In its plane the bed is centred on the farthest vertex, or on the middle of the
    body's extent when ``vertices`` are given: centred on a vertex near the head or
    the heels, a 3 m bed ends a few centimetres past the feet or the head, and a
    blanket hanging over that edge falls past the bed and never comes to rest.
    """
    centre = axes.origin + axes.away * (axes.depth_m + distance_m + thickness_m / 2.0)
    if vertices is not None:
        c = axes.coords(vertices)
        mid = (c.min(axis=0) + c.max(axis=0)) / 2.0
        centre = centre + mid[0] * axes.right + mid[1] * axes.up
    return _matrix(axes.rotation, centre)


#: The floor reaches this far past the bed on every side (a 2.2 m blanket 0.45 m off
#: the middle of a 0.9 m bed hangs 1.1 m past its edge), and is this thick.
FLOOR_MARGIN_M = 1.5
FLOOR_THICKNESS_M = 0.05


def floor_under(
    bed_matrix: np.ndarray, axes: BedAxes, bed_size: tuple[float, float, float]
) -> tuple[np.ndarray, tuple[float, float, float]]:
    """The floor cuboid the bed stands on: under its bottom face along ``away``, in
    the bed's plane centred as it is and :data:`FLOOR_MARGIN_M` larger on every side."""
    M = np.array(bed_matrix, dtype=np.float64)
    M[:3, 3] = M[:3, 3] + axes.away * (bed_size[2] + FLOOR_THICKNESS_M) / 2.0
    size = (
        bed_size[0] + 2.0 * FLOOR_MARGIN_M,
        bed_size[1] + 2.0 * FLOOR_MARGIN_M,
        FLOOR_THICKNESS_M,
    )
    return M, size


def blanket_matrix(vertices: np.ndarray, axes: BedAxes, placement: BlanketPlacement) -> np.ndarray:
    """World matrix of the blanket plane (local XY = bed right/up, +Z to the camera).

    Depth: ``start_distance_m`` in front of the body's point nearest the camera along
    the bed's ``away`` axis, so a positive distance never intersects the body. In the
    plane: the centre of the body's extent on the bed axes, offset by
    ``center_up``/``center_right`` times that extent, and turned ``rotation_deg``
    about the bed's normal there.
    """
    c = axes.coords(vertices)
    lo, hi = c.min(axis=0), c.max(axis=0)
    mid, ext = (lo + hi) / 2.0, hi - lo
    r = mid[0] + placement.center_right * ext[0]
    u = mid[1] + placement.center_up * ext[1]
    a = lo[2] - placement.start_distance_m
    centre = axes.origin + r * axes.right + u * axes.up + a * axes.away
    if placement.rotation_deg == 0.0:
        return _matrix(axes.rotation, centre)
    return _matrix(axes.rotation @ _rotation_z(placement.rotation_deg), centre)


def _rotation_z(degrees: float) -> np.ndarray:
    """Counter-clockwise about local +Z (towards the camera): seen from the camera."""
    t = np.deg2rad(degrees)
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def gravity(axes: BedAxes, g_m_s2: float) -> np.ndarray:
    """Gravity perpendicular to the bed, away from the camera (paper)."""
    return axes.away * g_m_s2


def sun_direction(axes: BedAxes, elevation_deg: float) -> np.ndarray:
    """Unit vector towards the sun: ``elevation_deg`` above the bed plane, from the
    camera's side and its up direction, so the visible side of the blanket is lit."""
    e = np.deg2rad(elevation_deg)
    d = np.sin(e) * (-axes.away) + np.cos(e) * axes.up
    return d / np.linalg.norm(d)


def look_rotation(direction: np.ndarray) -> np.ndarray:
    """A rotation whose local +Z is ``direction`` (Blender lights shine down -Z)."""
    z = np.asarray(direction, dtype=np.float64)
    z = z / np.linalg.norm(z)
    helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def grid_plane(grid: int, width_m: float, length_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ((grid+1)^2, 3) and quads (grid^2, 4) of a plane in local XY."""
    n = grid + 1
    xs = np.linspace(-width_m / 2.0, width_m / 2.0, n)
    ys = np.linspace(-length_m / 2.0, length_m / 2.0, n)
    gx, gy = np.meshgrid(xs, ys)  # row j = y, column i = x
    verts = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(n * n)])
    idx = np.arange(n * n).reshape(n, n)
    quads = np.column_stack(
        [idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()]
    )
    return verts, quads


def quad_edges(quads: np.ndarray) -> np.ndarray:
    """Unique undirected edges (E, 2) of a quad mesh."""
    q = np.asarray(quads)
    e = np.concatenate([q[:, [0, 1]], q[:, [1, 2]], q[:, [2, 3]], q[:, [3, 0]]])
    e.sort(axis=1)
    return np.unique(e, axis=0)


class BodyDistance:
    """Nearest-vertex distances to one frame's body (a KD-tree over its vertices)."""

    def __init__(self, body_vertices: np.ndarray):
        self._tree = cKDTree(np.asarray(body_vertices, dtype=np.float64))

    def distances(self, points: np.ndarray) -> np.ndarray:
        d, _ = self._tree.query(np.asarray(points, dtype=np.float64), k=1)
        return d


ClothVerdict = Literal["ok", "fell_off", "unstable"]


@dataclass(frozen=True)
class ClothCheck:
    """Outcome of the per-frame checks on the simulated blanket."""

    verdict: ClothVerdict
    min_distance_m: float  # body to the blanket's nearest vertex (NaN if not finite)
    message: str = ""


def check_cloth(
    cloth_vertices: np.ndarray,
    body_vertices: np.ndarray,
    edges: np.ndarray,
    rest_lengths: np.ndarray,
    *,
    falloff_threshold_m: float,
    max_distance_m: float,
    max_stretch: float,
    max_stretched_fraction: float = 0.0,
) -> ClothCheck:
    """The per-frame checks, in order: blow-up by shape, fall-off, blow-up by distance.

    A non-finite position, or more than ``max_stretched_fraction`` of the edges
    stretched beyond ``max_stretch`` times their rest length, is a blow-up whatever
    the distance (a fraction of 0 means any one edge). Otherwise a blanket whose nearest
    vertex is farther than the threshold has fallen off (the paper's check). Only a
    blanket that still lies on the body but has a vertex farther than
    ``max_distance_m`` from it (a piece flung away) counts as a distance blow-up.
    """
    v = np.asarray(cloth_vertices, dtype=np.float64)
    finite = np.all(np.isfinite(v), axis=1)
    if not finite.all():
        bad = int(np.count_nonzero(~finite))
        return ClothCheck("unstable", float("nan"), f"{bad} cloth vertices are not finite")
    lengths = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    stretch = lengths / np.maximum(rest_lengths, 1e-12)
    d = BodyDistance(body_vertices).distances(v)
    min_d = float(d.min())
    over = stretch > max_stretch
    if over.any() and over.mean() > max_stretched_fraction:
        worst = int(np.argmax(stretch))
        return ClothCheck(
            "unstable",
            min_d,
            f"{int(over.sum())} of {len(over)} cloth edges ({over.mean():.1%}) stretched over"
            f" {max_stretch} times their rest length (limit {max_stretched_fraction:.1%});"
            f" edge {tuple(int(i) for i in edges[worst])} to {stretch[worst]:.1f} times",
        )
    if min_d > falloff_threshold_m:
        return ClothCheck(
            "fell_off",
            min_d,
            f"the blanket's nearest vertex is {min_d:.3f} m from the body"
            f" (threshold {falloff_threshold_m} m)",
        )
    far = float(d.max())
    if far > max_distance_m:
        return ClothCheck(
            "unstable",
            min_d,
            f"cloth vertex {int(np.argmax(d))} is {far:.2f} m from the body"
            f" (limit {max_distance_m} m)",
        )
    return ClothCheck("ok", min_d)


def bbox_of_points(
    uv: np.ndarray, width: int, height: int, margin_px: float
) -> tuple[float, float, float, float] | None:
    """Normalised Blender border (min_x, max_x, min_y, max_y; y up) around pixels.

    ``None`` when nothing is in view. Used for the ``fast`` profile's border render.
    """
    uv = uv[np.all(np.isfinite(uv), axis=1)]
    if len(uv) == 0:
        return None
    u0, v0 = uv.min(axis=0) - margin_px
    u1, v1 = uv.max(axis=0) + margin_px
    u0, u1 = np.clip([u0 + 0.5, u1 + 0.5], 0, width) / width
    v0, v1 = np.clip([v0 + 0.5, v1 + 0.5], 0, height) / height
    if u1 <= u0 or v1 <= v0:
        return None
    return float(u0), float(u1), float(1.0 - v1), float(1.0 - v0)


#: SMPL joints of the torso and legs: pelvis, hips, spine, knees, ankles, feet. The
#: coverage stop counts how many of them the blanket hides (the head and arms are not
#: what a bed blanket is meant to cover).
TORSO_LEG_JOINTS: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11)


def quad_triangles(quads: np.ndarray) -> np.ndarray:
    """(2Q, 3) triangles of a quad mesh (each quad split along its 0-2 diagonal)."""
    q = np.asarray(quads)
    return np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])


def first_crossing(
    points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray, eye: np.ndarray
) -> np.ndarray:
    """(N,) where the segment from ``eye`` to each point first crosses the mesh, as the
    fraction t in (0, 1) of the way; ``inf`` where it never does (Moeller-Trumbore,
    vectorised over points and triangles)."""
    p = np.asarray(points, dtype=np.float64)
    v = np.asarray(vertices, dtype=np.float64)
    tri = np.asarray(triangles)
    o = np.asarray(eye, dtype=np.float64)
    a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    e1, e2 = b - a, c - a  # (T, 3)
    d = p - o  # (N, 3): t in (0, 1) lies between the eye and the point
    s = o - a  # (T, 3)
    h = np.cross(d[:, None, :], e2[None, :, :])  # (N, T, 3)
    det = np.einsum("ntk,tk->nt", h, e1)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    u = np.einsum("ntk,tk->nt", h, s) * inv
    q = np.cross(s, e1)  # (T, 3)
    w = np.einsum("nk,tk->nt", d, q) * inv
    tt = np.einsum("tk,tk->t", e2, q)[None, :] * inv
    hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (tt > 0) & (tt < 1)
    return np.where(hit, tt, np.inf).min(axis=1)


def joint_coverage(
    joints: np.ndarray,
    cloth_vertices: np.ndarray,
    triangles: np.ndarray,
    eye: np.ndarray,
    which: tuple[int, ...] = TORSO_LEG_JOINTS,
    *,
    body: tuple[np.ndarray, np.ndarray] | None = None,
) -> float:
    """Share of the ``which`` joints that the blanket hides from the camera at ``eye``.

    A joint is inside the body, so a blanket lying on the body's camera side crosses
    the segment from the camera to it, and one hanging behind the body does not. With
    ``body`` (vertices, faces) the blanket must also be the first thing the segment
    crosses: a blanket bunched behind the near leg lies in front of the far leg's
    joints but is held out by the near leg, so it hides nothing in the image.
    """
    pts = np.asarray(joints, dtype=np.float64)[list(which)]
    t_cloth = first_crossing(pts, cloth_vertices, triangles, eye)
    hidden = np.isfinite(t_cloth)
    if body is not None:
        t_body = first_crossing(pts, body[0], body[1], eye)
        hidden &= t_cloth < t_body
    return float(hidden.mean())


def max_vertex_speed(previous: np.ndarray, current: np.ndarray, fps: float) -> float:
    """Largest vertex speed (m/s) between two consecutive frames of the cloth."""
    step = np.linalg.norm(np.asarray(current) - np.asarray(previous), axis=1)
    return float(step.max() * fps)
