"""Video frames for the sample: the SMPL bodies rasterised over a ground plane.

The frames must show the people where 3DPW's poses and cameras put them, so a viewer
(or a test) can tell whether a rendered blanket lies on the person. Each frame is
drawn through the sequence's own K and world-to-camera pose (OpenCV axes): a sky
gradient and a checkered ground plane (world y = 0) computed per pixel outdoors, the
walls, floor and ceiling of a ward room (:func:`render_room`) around a bed, then the
bodies' triangles with OpenCV, far to near (painter's algorithm), Lambert-shaded,
coloured per subject and per body part. Pixel centres sit at integer coordinates
(OpenCV's convention), so a point projects to pixel ``round(K @ x)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

_SHIFT = 4  # sub-pixel bits for cv2.fillConvexPoly
_NEAR_M = 0.05
_LIGHT_DIR = np.array([0.35, 0.85, 0.4]) / np.linalg.norm([0.35, 0.85, 0.4])

#: Body-part colour groups by SMPL joint (skin, shirt, trousers, shoes).
_SKIN_JOINTS = (12, 15, 20, 21, 22, 23)
_LEG_JOINTS = (0, 1, 2, 4, 5)
_SHOE_JOINTS = (7, 8, 10, 11)


@dataclass(frozen=True)
class Palette:
    """BGR colours of one subject (0..255)."""

    shirt: tuple[int, int, int]
    trousers: tuple[int, int, int]
    skin: tuple[int, int, int] = (150, 180, 225)
    shoes: tuple[int, int, int] = (40, 40, 45)

    def vertex_colors(self, part: np.ndarray) -> np.ndarray:
        """(V, 3) float colours from each vertex's body part (SMPL joint index)."""
        colors = np.tile(np.asarray(self.shirt, float), (len(part), 1))
        colors[np.isin(part, _LEG_JOINTS)] = self.trousers
        colors[np.isin(part, _SHOE_JOINTS)] = self.shoes
        colors[np.isin(part, _SKIN_JOINTS)] = self.skin
        return colors


PALETTES: tuple[Palette, ...] = (
    Palette(shirt=(200, 90, 40), trousers=(70, 50, 40)),  # blue shirt, dark trousers
    Palette(shirt=(40, 120, 230), trousers=(120, 110, 60)),  # orange shirt, teal trousers
    Palette(shirt=(60, 170, 60), trousers=(50, 50, 90)),
)


@dataclass(frozen=True)
class MeshDraw:
    """One body to draw: world-space vertices, faces and per-vertex colours."""

    vertices: np.ndarray  # (V, 3) world coordinates
    faces: np.ndarray  # (T, 3)
    colors: np.ndarray  # (V, 3) BGR 0..255


def render_background(
    K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int
) -> np.ndarray:
    """Sky gradient above, a checkered ground plane (y = 0, 0.5 m tiles) below."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    # Camera rays in world axes: R^T K^-1 [u, v, 1].
    m = (R.T @ np.linalg.inv(K)).astype(np.float32)
    rays = [m[i, 0] * u + m[i, 1] * v + m[i, 2] for i in range(3)]
    norm = np.sqrt(rays[0] ** 2 + rays[1] ** 2 + rays[2] ** 2)
    up = rays[1] / norm
    centre = (-R.T @ t).astype(np.float32)
    sky_low = np.array([235.0, 215.0, 190.0], np.float32)
    sky_high = np.array([200.0, 140.0, 90.0], np.float32)
    s = np.clip(up, 0.0, 1.0)[..., None] ** 0.6
    img = sky_low * (1 - s) + sky_high * s
    ground = rays[1] < -1e-3 * norm
    scale = np.where(ground, -centre[1] / np.where(ground, rays[1], -1.0), 0.0)
    gx = (centre[0] + rays[0] * scale) / 0.5
    gz = (centre[2] + rays[2] * scale) / 0.5
    checker = ((np.floor(gx) + np.floor(gz)) % 2)[..., None]
    base = checker * np.array([95.0, 140.0, 120.0], np.float32) + (1 - checker) * np.array(
        [70.0, 110.0, 95.0], np.float32
    )
    lines = (np.abs(gx - np.round(gx)) < 0.03) | (np.abs(gz - np.round(gz)) < 0.03)
    base[lines] = (200.0, 210.0, 210.0)
    fade = np.clip(scale * norm / 40.0, 0.0, 1.0)[..., None]
    ground_col = base * (1 - fade) + sky_low * fade
    img[ground] = ground_col[ground]
    return np.clip(img, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class Room:
    """A ward room, an axis-aligned box in world coordinates (metres): the floor at
    ``y = 0``, the ceiling at ``height_m``, the walls at ``x0..x1`` and ``z0..z1``."""

    x0: float
    x1: float
    z0: float
    z1: float
    height_m: float = 2.8


#: The room's colours (BGR): pale linoleum tiles, painted walls with a darker skirting
#: and a handrail's stripe, a white ceiling.
_FLOOR_BGR = (np.array([176.0, 186.0, 190.0]), np.array([160.0, 172.0, 178.0]))
_WALL_BGR = np.array([196.0, 214.0, 206.0])
_SKIRT_BGR = np.array([110.0, 118.0, 122.0])
_RAIL_BGR = np.array([150.0, 160.0, 150.0])
_CEILING_BGR = np.array([238.0, 240.0, 242.0])
_TILE_M = 0.4


def render_room(
    K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int, room: Room
) -> np.ndarray:
    """The inside of ``room`` as the camera (inside it) sees it: each pixel's ray ends
    on the nearest of the box's six faces, shaded by which face it is and where."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    m = R.T @ np.linalg.inv(K)
    rays = [m[i, 0] * u + m[i, 1] * v + m[i, 2] for i in range(3)]
    c = -R.T @ t
    lo = (room.x0, 0.0, room.z0)
    hi = (room.x1, room.height_m, room.z1)
    if not all(lo[i] < c[i] < hi[i] for i in range(3)):
        raise ValueError(f"the camera at {np.round(c, 3).tolist()} is outside the room {room}")
    big = np.full_like(u, np.inf)
    dist = []
    for i in range(3):  # the distance along the ray to the face it leaves through
        with np.errstate(divide="ignore", invalid="ignore"):
            d = np.where(rays[i] > 0, (hi[i] - c[i]) / rays[i], (lo[i] - c[i]) / rays[i])
        dist.append(np.where(np.isfinite(d) & (d > 0), d, big))
    axis = np.argmin(np.stack(dist), axis=0)
    d = np.min(np.stack(dist), axis=0)
    hit = [c[i] + rays[i] * d for i in range(3)]
    img = np.empty((height, width, 3), np.float64)
    floor = (axis == 1) & (rays[1] < 0)
    ceiling = (axis == 1) & (rays[1] > 0)
    wall = axis != 1
    tiles = ((np.floor(hit[0] / _TILE_M) + np.floor(hit[2] / _TILE_M)) % 2).astype(bool)
    img[floor & tiles] = _FLOOR_BGR[0]
    img[floor & ~tiles] = _FLOOR_BGR[1]
    img[ceiling] = _CEILING_BGR
    y = hit[1]
    img[wall] = _WALL_BGR
    img[wall & (y < 0.12)] = _SKIRT_BGR
    img[wall & (np.abs(y - 0.9) < 0.03)] = _RAIL_BGR
    # A little light falling off with distance, and the walls across the x axis darker:
    # the faces read as faces, not as one flat colour.
    img[wall & (axis == 0)] *= 0.88
    shade = np.clip(
        1.06 - 0.035 * d * np.sqrt(rays[0] ** 2 + rays[1] ** 2 + rays[2] ** 2), 0.75, 1.0
    )
    return np.clip(img * shade[..., None], 0, 255).astype(np.uint8)


def draw_meshes(
    image: np.ndarray,
    meshes: Sequence[MeshDraw],
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
) -> np.ndarray:
    """Draw the meshes' camera-facing triangles onto ``image`` (in place), far to near."""
    polys: list[np.ndarray] = []
    depths: list[np.ndarray] = []
    colors: list[np.ndarray] = []
    for mesh in meshes:
        cam = mesh.vertices @ R.T + t
        tri = cam[mesh.faces]  # (T, 3, 3)
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        centroid = tri.mean(axis=1)
        front = np.einsum("ij,ij->i", normal, centroid) < 0
        front &= tri[:, :, 2].min(axis=1) > _NEAR_M
        if not front.any():
            continue
        tri = tri[front]
        uvw = tri @ K.T
        uv = uvw[:, :, :2] / uvw[:, :, 2:3]
        world_n = normal[front] @ R  # back to world axes (R^T n)
        world_n /= np.maximum(np.linalg.norm(world_n, axis=1, keepdims=True), 1e-12)
        shade = 0.35 + 0.65 * np.clip(world_n @ _LIGHT_DIR, 0.0, 1.0)
        base = mesh.colors[mesh.faces[front]].mean(axis=1)
        polys.append(uv)
        depths.append(centroid[front][:, 2])
        colors.append(base * shade[:, None])
    if not polys:
        return image
    uv_all = np.concatenate(polys)
    depth = np.concatenate(depths)
    col = np.clip(np.concatenate(colors), 0, 255)
    h, w = image.shape[:2]
    inside = (
        (uv_all[:, :, 0].max(axis=1) >= 0)
        & (uv_all[:, :, 0].min(axis=1) < w)
        & (uv_all[:, :, 1].max(axis=1) >= 0)
        & (uv_all[:, :, 1].min(axis=1) < h)
    )
    order = np.argsort(-depth[inside], kind="stable")
    pts = np.round(uv_all[inside][order] * (1 << _SHIFT)).astype(np.int32)
    # Colour rows go to OpenCV as they are (it rounds and saturates them).
    for p, c in zip(pts, col[inside][order], strict=True):
        cv2.fillConvexPoly(image, p, c, cv2.LINE_8, _SHIFT)
    return image
