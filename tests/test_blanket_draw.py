"""The varied blanket and the fabrics in physical units, without Blender: the draw per
seed (deterministic, varied, in range, where it says), the solver settings per grid
(the same weight, drag, stretch and bending per area on any grid), and that the
paper's presets keep their digests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from farm.contract import (
    BLANKET_PRESETS,
    FABRICS,
    BlanketDraw,
    ClothSettings,
    JobSpec,
    SceneSettings,
)
from farm.scene import blanket_draw as bd
from farm.scene import geometry
from farm.scene.cloth_track import ClothTrack, read_track, write_track
from farm.scene.fabric import (
    BENDING_DAMPING_PER_KG,
    SOLVER_TIME_S,
    STRETCH_DAMPING_TIME,
    bending_length_m,
    cloth_solver,
    grid_spacing,
    solver_settings,
    terminal_speed_m_s,
)
from farm.scene.scene_plan import build_scene_plan
from tests.test_scene_plan import _inputs, _spec

VARIED = BLANKET_PRESETS["varied"]
EXTENT = (0.6, 1.7)
PAPER_CLOTH = ClothSettings()


def _draw(seed: int, cloth: ClothSettings = PAPER_CLOTH) -> BlanketDraw:
    return bd.draw_blanket(seed, VARIED, cloth, EXTENT)


def test_the_same_seed_draws_the_same_blanket() -> None:
    for seed in (0, 1, 12345, 2**31 - 1):
        assert _draw(seed) == _draw(seed)


def test_different_seeds_vary_every_draw() -> None:
    draws = [_draw(s) for s in range(300)]
    for key in ("width_m", "center_up", "center_right", "rotation_deg"):
        values = {getattr(d.placement, key) for d in draws}
        assert len(values) == len(draws), key
    # The length follows the edges; those within a towel's and a duvet's vary too.
    free = [d.placement.length_m for d in draws if d.placement.length_m > bd.LENGTH_RANGE_M[0]]
    assert len(set(free)) == len(free) > len(draws) // 2
    assert len({d.placement.start_distance_m for d in draws}) == len(draws)
    fabrics = [d.fabric for d in draws]
    for name in bd.FABRIC_CHOICES:  # each about a third
        assert 70 <= fabrics.count(name) <= 130, (name, fabrics.count(name))


def test_draws_stay_in_their_ranges_and_fill_them() -> None:
    draws = [_draw(s) for s in range(2000)]

    def check(values: list[float], lo: float, hi: float) -> None:
        a = np.asarray(values)
        assert a.min() >= lo and a.max() <= hi
        span = hi - lo  # uniform: the extremes come close to both ends
        assert a.min() < lo + 0.02 * span and a.max() > hi - 0.02 * span

    check([d.placement.width_m for d in draws], *bd.RANGES["width_m"])
    lengths = np.asarray([d.placement.length_m for d in draws])
    assert lengths.min() == bd.LENGTH_RANGE_M[0] and lengths.max() <= bd.LENGTH_RANGE_M[1]
    check([d.upper_edge for d in draws], *bd.RANGES["upper_edge"])
    # The lower edge is the drawn one where the length is not bounded, so its range is
    # filled; a bounded length moves it (a towel's length down, a duvet's up).
    lo, hi = bd.RANGES["lower_edge"]
    free = [d.lower_edge for d in draws if bd.LENGTH_RANGE_M[0] < d.placement.length_m
            < bd.LENGTH_RANGE_M[1]]  # fmt: skip
    assert lo <= min(free) < lo + 0.02 * (hi - lo) and hi - 0.1 < max(free) <= hi
    assert all(d.lower_edge < d.upper_edge for d in draws)
    check([d.placement.rotation_deg for d in draws], *bd.RANGES["rotation_deg"])
    check([d.offset_m for d in draws], *bd.RANGES["offset_m"])
    check([d.placement.start_distance_m for d in draws], *bd.RANGES["drop_m"])
    for d in draws:
        # The length is the edges' span along the middle line, unless a towel's or a
        # duvet's length bounds it.
        span = bd.length_for_edges(d.upper_edge, d.lower_edge, d.placement.rotation_deg, EXTENT[1])
        assert d.placement.length_m == pytest.approx(span)
        assert d.placement.draw == "fixed"
        assert d.body_extent_m == EXTENT
        assert d.placement.center_right * EXTENT[0] == pytest.approx(d.offset_m)


def test_a_fabric_the_cloth_names_is_kept_and_the_rest_drawn_alike() -> None:
    for seed in range(20):
        free, fixed = _draw(seed), _draw(seed, ClothSettings(fabric="duvet"))
        assert fixed.fabric == "duvet"
        assert fixed.placement == free.placement


def _top_edge_on_middle_line(plan, body: np.ndarray, side: float = 1.0) -> float:
    """Where the planned blanket's upper edge (``side`` -1: its lower edge) crosses the
    body's middle line, as a fraction of the body's extent along up from its lower end."""
    M, b = plan.blanket_matrix, plan.blanket
    c = plan.axes.coords(body)
    lo, hi = c.min(axis=0), c.max(axis=0)
    mid = (lo + hi) / 2
    # The upper edge, in world coordinates, sampled densely; its point nearest the middle.
    # The lower edge of a short diagonal blanket off to one side may end before the
    # middle line: its line is followed past the corner.
    reach = b.width_m / 2 + (0.0 if side > 0 else 2.0)
    s = np.linspace(-reach, reach, 20001 if side > 0 else 60001)
    y = np.full_like(s, side * b.length_m / 2)
    local = np.column_stack([s, y, np.zeros_like(s), np.ones_like(s)])
    edge = plan.axes.coords((local @ M.T)[:, :3])
    k = int(np.argmin(np.abs(edge[:, 0] - mid[0])))
    assert abs(edge[k, 0] - mid[0]) < 1e-3  # it does cross the middle line
    return float((edge[k, 1] - lo[1]) / (hi[1] - lo[1]))


def test_the_planned_blanket_has_the_drawn_upper_edge_rotation_and_drop(tmp_path: Path) -> None:
    inputs = _inputs(tmp_path)
    body = inputs.vertices[0].astype(np.float64)
    for seed in range(12):
        plan = build_scene_plan(
            _spec(tmp_path, seed=seed, scene=SceneSettings.preset("varied")), inputs
        )
        d = plan.blanket_draw
        assert d is not None and plan.blanket == d.placement and plan.cloth.fabric == d.fabric
        assert d.body_extent_m == pytest.approx(bd.body_extent(body, plan.axes))
        assert _top_edge_on_middle_line(plan, body) == pytest.approx(d.upper_edge, abs=2e-3)
        # The recorded lower edge is the blanket's, bounded length or not.
        assert _top_edge_on_middle_line(plan, body, side=-1.0) == pytest.approx(
            d.lower_edge, abs=2e-3
        )
        # Rotated in the bed's plane: the blanket's normal is still the bed's.
        R = plan.blanket_matrix[:3, :3]
        np.testing.assert_allclose(R[:, 2], -plan.axes.away, atol=1e-12)
        angle = np.rad2deg(np.arctan2(R[:, 0] @ plan.axes.up, R[:, 0] @ plan.axes.right))
        assert angle == pytest.approx(d.placement.rotation_deg)
        # The drop: its gap to the body's nearest point towards the camera.
        gap = (
            plan.axes.coords(body)[:, 2].min()
            - plan.axes.coords(plan.blanket_matrix[None, :3, 3])[0, 2]
        )
        assert gap == pytest.approx(d.placement.start_distance_m)


def test_a_fixed_preset_plans_as_before(tmp_path: Path) -> None:
    inputs = _inputs(tmp_path)
    for name in ("paper", "full_body"):
        plan = build_scene_plan(_spec(tmp_path, scene=SceneSettings.preset(name)), inputs)
        assert plan.blanket_draw is None
        assert plan.blanket == BLANKET_PRESETS[name] and plan.cloth == ClothSettings()
        np.testing.assert_array_equal(plan.blanket_matrix[:3, :3], plan.axes.rotation)


def test_a_given_draw_replaces_the_seed_s(tmp_path: Path) -> None:
    """A render variant (a seed of its own) places the simulation's blanket."""
    inputs = _inputs(tmp_path)
    scene = SceneSettings.preset("varied")
    sim = build_scene_plan(_spec(tmp_path, seed=3, scene=scene), inputs)
    other = build_scene_plan(_spec(tmp_path, seed=4, scene=scene), inputs)
    assert other.blanket_draw != sim.blanket_draw
    render = build_scene_plan(
        _spec(tmp_path, seed=4, scene=scene), inputs, blanket_draw=sim.blanket_draw
    )
    assert render.blanket_draw == sim.blanket_draw
    np.testing.assert_array_equal(render.blanket_matrix, sim.blanket_matrix)


def test_the_bed_is_drawn_in_its_ranges_after_every_other_field() -> None:
    draws = [_draw(s) for s in range(400)]
    for d in draws:
        assert d.bed_size_m is not None and d.body_reach_m == (EXTENT[0] / 2, EXTENT[1] / 2)
        for size, extent, (lo, hi) in zip(
            d.bed_size_m, EXTENT, bd.BED_RANGES.values(), strict=True
        ):
            # The drawn size, or the size the body needs where it is larger.
            needed = extent + 2 * bd.BED_MARGIN_M
            assert max(lo, needed) <= size + 1e-12 and size <= max(hi, needed)
    widths = [d.bed_size_m[0] for d in draws if d.bed_size_m]
    assert min(widths) < 0.92 and max(widths) > 1.03 and len(set(widths)) == len(widths)
    # Narrower than every blanket (1.2 m at least): each hangs over the bed's sides.
    assert all(d.placement.width_m > d.bed_size_m[0] for d in draws if d.bed_size_m)


def test_the_bed_covers_where_the_body_reaches_over_the_video() -> None:
    still = _draw(5)
    walker = bd.draw_blanket(5, VARIED, PAPER_CLOTH, EXTENT, reach_m=(1.6, 1.05))
    assert walker.bed_size_m == pytest.approx(
        (2 * (1.6 + bd.BED_MARGIN_M), 2 * (1.05 + bd.BED_MARGIN_M))
    )
    # The reach only sizes the bed: every other draw is the seed's.
    assert (
        walker.model_copy(
            update={"bed_size_m": still.bed_size_m, "body_reach_m": still.body_reach_m}
        )
        == still
    )
    axes = geometry.BedAxes(
        origin=np.zeros(3), away=np.array([0.0, 0.0, 1.0]), up=np.array([0.0, 1.0, 0.0]),
        right=np.array([1.0, 0.0, 0.0]),
    )  # fmt: skip
    body = np.array([[-0.3, 0.0, 0.0], [0.3, 1.7, 0.1]])
    track = np.stack([body, body + [1.5, 0.0, 0.0]])  # steps 1.5 m to the right
    assert bd.body_reach(body, track, axes) == pytest.approx((1.8, 0.85))
    assert bd.body_reach(body, track, axes, centred_on_body=False) == pytest.approx((1.8, 1.7))


def test_the_varied_plan_builds_the_drawn_bed_and_a_fixed_preset_the_scene_s(
    tmp_path: Path,
) -> None:
    inputs = _inputs(tmp_path)
    plan = build_scene_plan(_spec(tmp_path, seed=2, scene=SceneSettings.preset("varied")), inputs)
    d = plan.blanket_draw
    assert d is not None and d.bed_size_m is not None
    assert d.bed_height_m is not None
    assert bd.BED_HEIGHT_RANGE_M[0] <= d.bed_height_m <= bd.BED_HEIGHT_RANGE_M[1]
    assert plan.bed_size_m == (*d.bed_size_m, d.bed_height_m)
    # The floor: under the bed's bottom face, parallel to it, larger on every side.
    assert plan.floor_matrix is not None and plan.floor_size_m is not None
    np.testing.assert_array_equal(plan.floor_matrix[:3, :3], plan.bed_matrix[:3, :3])
    bed_bottom = plan.axes.away @ plan.bed_matrix[:3, 3] + d.bed_height_m / 2
    floor_top = plan.axes.away @ plan.floor_matrix[:3, 3] - plan.floor_size_m[2] / 2
    assert floor_top == pytest.approx(bed_bottom)
    in_plane = plan.floor_matrix[:3, 3] - plan.bed_matrix[:3, 3]
    assert abs(in_plane @ plan.axes.right) < 1e-9 and abs(in_plane @ plan.axes.up) < 1e-9
    for k in (0, 1):
        assert plan.floor_size_m[k] == pytest.approx(d.bed_size_m[k] + 2 * geometry.FLOOR_MARGIN_M)
    body = inputs.vertices[0].astype(np.float64)
    assert d.body_reach_m == pytest.approx(bd.body_reach(body, inputs.vertices, plan.axes))
    paper = build_scene_plan(_spec(tmp_path, seed=2, scene=SceneSettings.preset("paper")), inputs)
    assert paper.bed_size_m == SceneSettings().bed_size_m == (3.0, 3.0, 0.3)
    assert paper.floor_matrix is None and paper.floor_size_m is None
    # A draw recorded before beds were drawn builds the scene's bed.
    old = d.model_copy(update={"bed_size_m": None, "body_reach_m": None, "bed_height_m": None})
    render = build_scene_plan(
        _spec(tmp_path, seed=2, scene=SceneSettings.preset("varied")), inputs, blanket_draw=old
    )
    assert render.bed_size_m == SceneSettings().bed_size_m and render.floor_matrix is None


def test_the_cloth_track_keeps_the_draw(tmp_path: Path) -> None:
    draw = _draw(9)
    n = (4 + 1) ** 2
    base = dict(
        video="v",
        spec_digest="d",
        grid=4,
        width_m=draw.placement.width_m,
        length_m=draw.placement.length_m,
        frames=np.arange(2, dtype=np.int32),
        vertices=np.zeros((2, n, 3), np.float32),
        min_body_distance_m=np.zeros(2, np.float32),
        coverage=np.zeros(2, np.float32),
        settle_frames=30,
        settle_residual_m_s=0.05,
        stop_reason="track_end",
        stop_frame=None,
        message="",
    )
    write_track(tmp_path / "a.npz", ClothTrack(**base, blanket_draw=draw))
    assert read_track(tmp_path / "a.npz")[0].blanket_draw == draw
    fixed = ClothTrack(**base)
    assert "blanket_draw" not in fixed.header()  # a fixed preset's track is as before
    write_track(tmp_path / "b.npz", fixed)
    assert read_track(tmp_path / "b.npz")[0].blanket_draw is None


# -- the fabrics ---------------------------------------------------------------------


def test_fabric_densities_are_the_issue_s() -> None:
    assert FABRICS["sheet"].areal_density_kg_m2 == pytest.approx(0.15)
    assert 0.3 <= FABRICS["blanket"].areal_density_kg_m2 <= 0.6
    assert 1.0 <= FABRICS["duvet"].areal_density_kg_m2 <= 1.5
    # Heavier fabrics are stiffer and thicker; all fall at 1-2 m/s in the linear drag.
    order = [FABRICS[n] for n in ("sheet", "blanket", "duvet")]
    for key in ("bending_rigidity_n_m", "thickness_m"):
        values = [getattr(f, key) for f in order]
        assert values == sorted(values)
    lengths = [bending_length_m(f) for f in order]
    assert 0.01 < lengths[0] < 0.025 and 0.05 < lengths[2] < 0.12
    speeds = [terminal_speed_m_s(f) for f in order]
    assert all(1.0 < s < 2.0 for s in speeds), speeds


@pytest.mark.parametrize("name", list(FABRICS))
def test_vertex_mass_is_areal_density_times_area_over_the_vertices(name: str) -> None:
    f = FABRICS[name]
    for grid in (10, 40, 75, 150):
        s = solver_settings(f, 1.5, 1.2, grid)
        n = (grid + 1) ** 2
        assert s.mass_kg == pytest.approx(f.areal_density_kg_m2 * 1.5 * 1.2 / n)
        assert s.mass_kg * n == pytest.approx(s.total_mass_kg)
        assert s.total_mass_kg == pytest.approx(f.areal_density_kg_m2 * 1.8)
        assert s.collision_distance_m == f.thickness_m


@pytest.mark.parametrize("name", list(FABRICS))
def test_per_area_quantities_do_not_change_with_the_grid(name: str) -> None:
    """Per area: mass and drag over the area per vertex, stretch over the spacing
    (Blender divides a spring's setting by the mean spring length), bending times the
    spacing squared (an angular hinge), all in the solver's time unit (sqrt(0.001) s);
    the springs' damping over their stiffness is a time, the hinges' over the mass."""
    f = FABRICS[name]
    per_area = []
    for grid in (20, 50, 75, 120, 300):
        s = solver_settings(f, 2.0, 1.6, grid)
        a_v = 2.0 * 1.6 / (grid + 1) ** 2
        h = grid_spacing(grid, 2.0, 1.6)
        assert s.spacing_m == pytest.approx(h)
        per_area.append(
            (
                s.mass_kg / a_v,
                0.01 * s.air_damping / a_v / SOLVER_TIME_S,
                s.tension_stiffness / h / SOLVER_TIME_S**2,
                s.bending_stiffness * h**2 / (20 * SOLVER_TIME_S**2),
                s.tension_damping * h / s.tension_stiffness,
                s.bending_damping / s.mass_kg,
            )
        )
    expected = (
        f.areal_density_kg_m2,
        f.air_drag_n_s_m3,
        f.stretch_n_m,
        f.bending_rigidity_n_m,
        STRETCH_DAMPING_TIME,
        BENDING_DAMPING_PER_KG,
    )
    for row in per_area:
        assert row == pytest.approx(expected)


def test_the_paper_cloth_has_no_fabric_and_keeps_its_numbers() -> None:
    cloth = ClothSettings()
    assert cloth.fabric == "paper" and cloth_solver(cloth, VARIED) is None
    assert (cloth.mass_kg, cloth.bending_stiffness, cloth.air_damping) == (0.3, 0.5, 1.0)
    assert cloth.collision_distance_m == 0.0005
    assert cloth_solver(ClothSettings(fabric="sheet", grid=30), VARIED) == solver_settings(
        FABRICS["sheet"], VARIED.width_m, VARIED.length_m, 30
    )


def _digest(scene: SceneSettings) -> str:
    return JobSpec(
        dataset_root=Path("/d"),
        smpl_dir=Path("/m"),
        split="test",
        sequence="seq",
        subject=0,
        start_frame=0,
        seed=5,
        output_dir=Path("/o"),
        scene=scene,
    ).digest()


def test_the_fixed_presets_keep_their_digests() -> None:
    """Digests computed before fabrics and varied blankets existed (main at 78df723)."""
    assert _digest(SceneSettings.preset("paper")) == "0f9da0e3d2efc420"
    assert _digest(SceneSettings.preset("full_body")) == "6a68426a919a3441"
    # The new fields count away from their defaults.
    varied = _digest(SceneSettings.preset("varied"))
    duvet = _digest(SceneSettings(cloth=ClothSettings(fabric="duvet")))
    assert len({varied, duvet, "0f9da0e3d2efc420"}) == 3


def test_body_extent_is_along_the_bed_axes() -> None:
    axes = geometry.BedAxes(
        origin=np.zeros(3),
        away=np.array([0.0, 0.0, -1.0]),
        up=np.array([0.0, 1.0, 0.0]),
        right=np.array([-1.0, 0.0, 0.0]),
    )
    pts = np.array([[0.0, 0.0, 0.0], [0.5, 1.8, 0.3]])
    assert bd.body_extent(pts, axes) == pytest.approx((0.5, 1.8))
