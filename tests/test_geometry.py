"""Scene geometry without Blender: camera model, placement, checks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from farm.contract import BlanketPlacement
from farm.scene import geometry as g


def _blender_project(cam: g.BlenderCamera, M: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Project world points the way Blender's camera does, from its own parameters.

    Re-implements Blender's view-plane computation (BKE_camera_params_compute_viewplane)
    from lens, sensor, fit, shift and pixel aspect, independently of how
    :func:`farm.scene.geometry.blender_camera` derived them, so a wrong derivation fails.
    """
    winx, winy = cam.resolution_x, cam.resolution_y
    ycor = cam.pixel_aspect_y / cam.pixel_aspect_x
    if cam.sensor_fit == "HORIZONTAL":
        viewfac, sensor = winx, cam.sensor_width_mm
    else:
        viewfac, sensor = ycor * winy, cam.sensor_height_mm
    pixsize = sensor / cam.lens_mm / viewfac  # view-plane units per x pixel at depth 1
    xmin = (-0.5 * winx + cam.shift_x * viewfac) * pixsize
    ymin = (-0.5 * ycor * winy + cam.shift_y * viewfac) * pixsize
    # Blender camera space: looks down -Z, +Y up.
    Xc = (X - M[:3, 3]) @ M[:3, :3]
    xv, yv = Xc[:, 0] / -Xc[:, 2], Xc[:, 1] / -Xc[:, 2]
    col = (xv - xmin) / pixsize  # from the left edge, in pixels
    row_from_bottom = (yv - ymin) / (pixsize * ycor)
    u = col - 0.5
    v = (winy - row_from_bottom) - 0.5
    return np.column_stack([u, v])


def _random_pose(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    R = Rotation.from_euler("xyz", rng.uniform(-0.5, 0.5, 3)).as_matrix()
    # camera ~4 m in front of the origin
    t = np.array([0.1, -0.2, 4.0]) + rng.uniform(-0.3, 0.3, 3)
    return R, t


@pytest.mark.parametrize(
    ("K", "size", "scale"),
    [
        (np.array([[1961.0, 0, 540.0], [0, 1969.0, 960.0], [0, 0, 1]]), (1080, 1920), 1.0),
        (np.array([[1500.0, 0, 970.0], [0, 1500.0, 530.0], [0, 0, 1]]), (1920, 1080), 0.5),
        (np.array([[800.0, 0, 300.0], [0, 600.0, 260.0], [0, 0, 1]]), (640, 480), 1.0),
        (np.array([[600.0, 0, 330.0], [0, 800.0, 250.0], [0, 0, 1]]), (480, 640), 0.25),
    ],
)
def test_blender_camera_reproduces_K(K: np.ndarray, size: tuple[int, int], scale: float) -> None:
    rng = np.random.default_rng(1)
    cam = g.blender_camera(K, *size, scale=scale)
    R, t = _random_pose(rng)
    M = g.camera_to_world_blender(R, t)
    X = rng.uniform(-1, 1, (200, 3))
    expected, depth = g.world_to_pixels(X, cam.K, R, t)
    assert np.all(depth > 0)
    got = _blender_project(cam, M, X)
    np.testing.assert_allclose(got, expected, atol=1e-6)
    assert cam.pixel_aspect_x >= 1.0 and cam.pixel_aspect_y >= 1.0
    assert (cam.resolution_x, cam.resolution_y) == g.render_resolution(*size, scale)
    # the fitted side is the larger one, as Blender's AUTO fit would pick
    wide = cam.resolution_x * cam.pixel_aspect_x >= cam.resolution_y * cam.pixel_aspect_y
    assert cam.sensor_fit == ("HORIZONTAL" if wide else "VERTICAL")


def test_scaled_intrinsics_keep_pixel_edges() -> None:
    K = np.array([[1000.0, 0, 539.5], [0, 1000.0, 959.5], [0, 0, 1]])
    Ks = g.scale_intrinsics(K, 0.5, 0.5)
    # principal point at the exact image centre stays at the centre
    assert Ks[0, 2] == pytest.approx((540 - 1) / 2)
    assert Ks[1, 2] == pytest.approx((960 - 1) / 2)
    assert Ks[0, 0] == 500.0


def test_blender_camera_rejects_bad_K() -> None:
    with pytest.raises(ValueError, match="focal"):
        g.blender_camera(np.diag([0.0, 1.0, 1.0]), 10, 10)
    with pytest.raises(ValueError, match="skew"):
        g.blender_camera(np.array([[100.0, 5, 5], [0, 100, 5], [0, 0, 1]]), 10, 10)


def test_camera_to_world_blender_axes() -> None:
    rng = np.random.default_rng(2)
    R, t = _random_pose(rng)
    M = g.camera_to_world_blender(R, t)
    np.testing.assert_allclose(M[:3, 3], -R.T @ t)
    np.testing.assert_allclose(M[:3, :3] @ M[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(M[:3, :3]) == pytest.approx(1.0)
    # Blender looks down local -Z = OpenCV +Z (forward); local +Y = OpenCV -Y (up)
    np.testing.assert_allclose(M[:3, :3] @ [0, 0, -1], R.T @ [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(M[:3, :3] @ [0, 1, 0], R.T @ [0, -1, 0], atol=1e-12)


def _body(rng: np.random.Generator) -> np.ndarray:
    """A rough standing 'body': an ellipsoid cloud 1.7 m tall around the origin."""
    p = rng.normal(size=(3000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return p * [0.25, 0.85, 0.15]


def test_camera_ray_axes() -> None:
    rng = np.random.default_rng(3)
    body = _body(rng)
    R = Rotation.from_euler("y", 0.4).as_matrix()
    t = np.array([0.0, 0.0, 4.0])
    axes = g.bed_axes(body, R, t, reading="camera_ray")
    c = g.camera_center(R, t)
    d = np.linalg.norm(body - c, axis=1)
    np.testing.assert_allclose(axes.origin, body[np.argmax(d)])
    # away points from the camera through the farthest vertex
    np.testing.assert_allclose(axes.away, (axes.origin - c) / d.max(), atol=1e-12)
    B = np.column_stack([axes.right, axes.up, axes.away])
    np.testing.assert_allclose(B.T @ B, np.eye(3), atol=1e-12)
    assert np.linalg.det(axes.rotation) == pytest.approx(1.0)
    # up is "up in the camera's view": it projects to the image's -v direction
    uv0, _ = g.world_to_pixels(axes.origin[None], np.eye(3), R, t)
    uv1, _ = g.world_to_pixels((axes.origin + 0.1 * axes.up)[None], np.eye(3), R, t)
    assert uv1[0, 1] < uv0[0, 1]
    assert abs(uv1[0, 0] - uv0[0, 0]) < 1e-9  # no sideways component in the image
    # every body vertex lies in front of the plane through the farthest vertex
    assert np.all(axes.coords(body)[:, 2] <= 1e-9)


def test_bed_and_blanket_placement() -> None:
    rng = np.random.default_rng(4)
    body = _body(rng)
    R, t = np.eye(3), np.array([0.0, 0.0, 3.0])
    axes = g.bed_axes(body, R, t, reading="camera_ray")
    bed = g.bed_matrix(axes, distance_m=0.05, thickness_m=0.3)
    front = bed[:3, 3] + bed[:3, :3] @ [0, 0, 0.15]  # local +Z face, towards the camera
    depth = axes.coords(front[None])[0, 2]
    assert depth == pytest.approx(0.05)
    placement = BlanketPlacement(start_distance_m=0.05, center_up=-0.3, center_right=0.1)
    M = g.blanket_matrix(body, axes, placement)
    np.testing.assert_allclose(M[:3, :3], axes.rotation)
    c = axes.coords(body)
    bc = axes.coords(M[:3, 3][None])[0]
    assert bc[2] == pytest.approx(c[:, 2].min() - 0.05)  # 5 cm in front of the nearest point
    ext = c.max(0) - c.min(0)
    mid = (c.max(0) + c.min(0)) / 2
    assert bc[1] == pytest.approx(mid[1] - 0.3 * ext[1])
    assert bc[0] == pytest.approx(mid[0] + 0.1 * ext[0])
    gvec = g.gravity(axes, 9.81)
    assert np.linalg.norm(gvec) == pytest.approx(9.81)
    # gravity is perpendicular to the bed's faces and points away from the camera
    assert gvec @ axes.up == pytest.approx(0, abs=1e-12)
    assert gvec @ axes.right == pytest.approx(0, abs=1e-12)
    assert gvec @ (axes.origin - g.camera_center(R, t)) > 0


def test_sun_and_look_rotation() -> None:
    rng = np.random.default_rng(5)
    axes = g.bed_axes(_body(rng), np.eye(3), np.array([0, 0, 3.0]), reading="camera_ray")
    d = g.sun_direction(axes, 50.0)
    assert np.degrees(np.arcsin(d @ -axes.away)) == pytest.approx(50.0)
    L = g.look_rotation(d)
    np.testing.assert_allclose(L[:, 2], d, atol=1e-12)
    np.testing.assert_allclose(L.T @ L, np.eye(3), atol=1e-12)
    assert np.linalg.det(L) == pytest.approx(1.0)


def test_grid_plane() -> None:
    verts, quads = g.grid_plane(3, 1.2, 0.9)
    assert verts.shape == (16, 3) and quads.shape == (9, 4)
    edges = g.quad_edges(quads)
    assert len(edges) == 2 * 3 * 4
    lengths = np.linalg.norm(verts[edges[:, 0]] - verts[edges[:, 1]], axis=1)
    assert set(np.round(lengths, 9)) == {0.4, 0.3}


def _flat_blanket_over(body: np.ndarray, gap: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    verts, quads = g.grid_plane(10, 1.0, 1.0)
    verts = verts + [0, 0, body[:, 2].max() + gap]
    edges = g.quad_edges(quads)
    rest = np.linalg.norm(verts[edges[:, 0]] - verts[edges[:, 1]], axis=1)
    return verts, edges, rest


def test_check_cloth_verdicts() -> None:
    body = np.random.default_rng(6).uniform(-0.3, 0.3, (500, 3))
    cloth, edges, rest = _flat_blanket_over(body, 0.02)
    kw = {"falloff_threshold_m": 0.15, "max_distance_m": 2.0, "max_stretch": 3.0}
    ok = g.check_cloth(cloth, body, edges, rest, **kw)
    assert ok.verdict == "ok"
    expected = np.min(np.linalg.norm(cloth[:, None] - body[None], axis=2))
    assert ok.min_distance_m == pytest.approx(expected)
    assert float(g.BodyDistance(body).distances(cloth).min()) == pytest.approx(expected)

    fell = g.check_cloth(cloth + [0, 0, 1.0], body, edges, rest, **kw)
    assert fell.verdict == "fell_off" and "threshold" in fell.message
    # a blanket entirely far away has fallen off, even beyond the blow-up distance
    assert g.check_cloth(cloth + [0, 0, 10.0], body, edges, rest, **kw).verdict == "fell_off"

    nan = cloth.copy()
    nan[7] = np.nan
    assert g.check_cloth(nan, body, edges, rest, **kw).verdict == "unstable"

    stretched = cloth.copy()
    stretched[12] += [0, 0.5, 0]  # one vertex pulled far off: its edges stretch
    res = g.check_cloth(stretched, body, edges, rest, **kw)
    assert res.verdict == "unstable" and "stretched" in res.message

    # a snag of a few edges is tolerated up to the allowed fraction, not beyond:
    # the pulled vertex over-stretches its 4 edges of 220 (1.8 %)
    snag = g.check_cloth(stretched, body, edges, rest, **{**kw, "max_stretched_fraction": 0.02})
    assert snag.verdict == "ok"
    res = g.check_cloth(stretched, body, edges, rest, **{**kw, "max_stretched_fraction": 0.015})
    assert res.verdict == "unstable" and "4 of 220" in res.message

    flung = cloth.copy()
    flung[0] += [0, 0, 3.0]
    res = g.check_cloth(flung, body, edges, rest, **{**kw, "max_stretch": 1e9})
    assert res.verdict == "unstable" and "from the body" in res.message


def test_bbox_of_points() -> None:
    uv = np.array([[10.0, 20.0], [30.0, 5.0], [np.nan, 1.0]])
    box = g.bbox_of_points(uv, 100, 50, margin_px=0.0)
    assert box is not None
    x0, x1, y0, y1 = box
    assert x0 == pytest.approx(10.5 / 100) and x1 == pytest.approx(30.5 / 100)
    # Blender's border y runs from the bottom
    assert y1 == pytest.approx(1 - 5.5 / 50) and y0 == pytest.approx(1 - 20.5 / 50)
    assert g.bbox_of_points(np.array([[-50.0, -50.0], [-40.0, -45.0]]), 100, 50, 0.0) is None


def _standing_joints() -> np.ndarray:
    """24 SMPL-like joints of a body standing along +y (ankles low, head high)."""
    j = np.zeros((24, 3))
    j[:, 1] = np.linspace(-0.9, 0.7, 24)
    j[7], j[8] = [-0.1, -0.85, 0.0], [0.1, -0.85, 0.0]  # ankles
    j[15] = [0.0, 0.75, 0.0]  # head
    return j


@pytest.mark.parametrize("reading", ["camera_ray", "camera_axes", "body_axis"])
def test_bed_axes_readings_are_orthonormal_and_behind_the_body(reading: str) -> None:
    rng = np.random.default_rng(11)
    body = _body(rng)
    # A camera 3 m in front, 1 m above the pelvis, looking down at it (pitch ~18 deg).
    R = Rotation.from_euler("x", -np.arctan2(1.0, 3.0)).as_matrix()
    c = np.array([0.0, 1.0, 3.0])
    R = R @ np.diag([1.0, -1.0, -1.0])  # OpenCV axes: z forward towards -world z
    t = -R @ c
    axes = g.bed_axes(body, R, t, reading=reading, joints=_standing_joints())  # type: ignore[arg-type]
    B = np.column_stack([axes.right, axes.up, axes.away])
    np.testing.assert_allclose(B.T @ B, np.eye(3), atol=1e-12)
    assert np.linalg.det(axes.rotation) == pytest.approx(1.0)
    assert axes.away @ (np.zeros(3) - c) > 0  # away from the camera
    assert axes.up @ -R[1] > 0  # up in the camera's view
    if reading == "camera_axes":
        np.testing.assert_allclose(axes.away, R[2], atol=1e-12)
    if reading == "body_axis":
        # the bed is parallel to the body: gravity has no component along it
        long_axis = g.body_long_axis(_standing_joints())
        assert axes.away @ long_axis == pytest.approx(0.0, abs=1e-12)
        np.testing.assert_allclose(axes.up, long_axis, atol=1e-12)
    if reading != "camera_ray":
        # "farthest" is depth along away: no vertex lies behind the origin's plane
        assert np.all(axes.coords(body)[:, 2] <= 1e-9)


def test_bed_axes_body_axis_needs_joints() -> None:
    with pytest.raises(ValueError, match="joints"):
        g.bed_axes(
            _body(np.random.default_rng(1)), np.eye(3), np.array([0, 0, 3.0]), reading="body_axis"
        )


def test_bed_behind_the_whole_track_and_centred_on_the_body() -> None:
    rng = np.random.default_rng(12)
    body = _body(rng)
    R, t = np.eye(3), np.array([0.0, 0.0, 3.0])  # camera at z = -3 looking along +z
    later = body + [0.0, 0.0, 0.2]  # a later frame reaches 20 cm deeper
    track = np.stack([body, later])
    axes = g.bed_axes(body, R, t, reading="camera_axes", track=track)
    assert axes.depth_m == pytest.approx(0.2)
    bed = g.bed_matrix(axes, distance_m=0.05, thickness_m=0.3, vertices=body)
    front = bed[:3, 3] + bed[:3, :3] @ [0, 0, 0.15]
    assert axes.coords(front[None])[0, 2] == pytest.approx(0.25)
    assert np.all(axes.coords(later)[:, 2] < axes.coords(front[None])[0, 2])
    # centred on the body's extent in the bed plane, not on the farthest vertex
    c = axes.coords(body)
    mid = (c.min(0) + c.max(0)) / 2
    np.testing.assert_allclose(axes.coords(bed[:3, 3][None])[0, :2], mid[:2], atol=1e-12)
    first_only = g.bed_axes(body, R, t, reading="camera_axes")
    assert first_only.depth_m == 0.0


def test_first_crossing_and_joint_coverage() -> None:
    verts, quads = g.grid_plane(8, 1.0, 1.0)  # the plane z = 0, 1 x 1 m
    tri = g.quad_triangles(quads)
    assert tri.shape == (2 * len(quads), 3)
    eye = np.array([0.0, 0.0, 2.0])
    pts = np.array(
        [
            [0.1, 0.2, -0.3],  # behind the plane, inside its outline: hidden
            [0.1, 0.2, 0.5],  # between the eye and the plane: visible
            [0.9, 0.0, -0.3],  # behind, but the ray passes beside the plane
            [0.0, 0.0, -0.0001],  # just behind the centre (a vertex of the grid)
        ]
    )
    hidden = np.isfinite(g.first_crossing(pts, verts, tri, eye))
    np.testing.assert_array_equal(hidden, [True, False, False, True])
    joints = np.zeros((24, 3))
    joints[:, 2] = 0.5  # every joint in front of the plane
    joints[list(g.TORSO_LEG_JOINTS[:3]), 2] = -0.2  # three behind it
    assert g.joint_coverage(joints, verts, tri, eye) == pytest.approx(3 / 12)


def test_max_vertex_speed() -> None:
    a = np.zeros((5, 3))
    b = a.copy()
    b[3] = [0.0, 0.003, 0.004]  # 5 mm in one frame
    assert g.max_vertex_speed(a, b, fps=30.0) == pytest.approx(0.15)


def test_joint_coverage_counts_only_a_blanket_in_front_of_the_body() -> None:
    """A blanket behind a near 'leg' (a plane between it and the joints) is held out
    by it: with the body given, those joints are not covered."""
    verts, quads = g.grid_plane(8, 1.0, 1.0)
    tri = g.quad_triangles(quads)
    eye = np.array([0.0, 0.0, 2.0])
    joints = np.zeros((24, 3))
    joints[:, 2] = -0.5  # every joint behind the blanket plane z = 0
    assert g.joint_coverage(joints, verts, tri, eye) == pytest.approx(1.0)
    leg = verts + [0.0, 0.0, 0.3]  # a surface of the body in front of the blanket
    assert g.joint_coverage(joints, verts, tri, eye, body=(leg, tri)) == 0.0
    behind = verts - [0.0, 0.0, 0.2]  # the body surface behind the blanket
    assert g.joint_coverage(joints, verts, tri, eye, body=(behind, tri)) == pytest.approx(1.0)
    np.testing.assert_array_equal(
        g.first_crossing(joints[:2], verts, tri, eye), [0.8, 0.8]
    )  # z = 0 is 2 / 2.5 of the way from the eye at z = 2 to z = -0.5
