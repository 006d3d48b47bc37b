"""A variant's look (``SceneSettings.look``): fabric pattern and light drawn per seed.

Without Blender: the default look is today's plan and today's digest exactly; the
"varied" look is a function of the seed, drawn apart from the colour (a seed's colour is
``blanket_color(seed)`` with either look), its sun stays in its cone and above the bed
plane, its patterns spread over every kind; the option reaches the scene from the
``[scene]`` table and from ``--look``.

With Blender: the pattern's nodes and UV map (one subprocess), and two variants of one
cloth track rendered with the varied look: the same blanket (masks), another look inside
it, a pattern where one was drawn. Their frames are saved side by side under
``test-artifacts/look/`` for a person to look at.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
from farm_testing import ROOT, farm_job_on_pair
from test_scene_plan import _fields_equal
from test_scene_plan import _inputs as scene_plan_inputs
from test_scene_plan import _spec as scene_plan_spec
from typer.testing import CliRunner

from farm.cli import app
from farm.cli.run_options import RunOptions
from farm.contract import JobSpec, JobStage, SceneSettings, variant_seed
from farm.scene import geometry
from farm.scene.scene_plan import (
    CHECKS_PER_M,
    FABRIC_KINDS,
    HEATHER_PER_M,
    PLAIN,
    STRIPES_PER_M,
    SUN_CONE_DEG,
    SUN_MIN_ELEVATION_DEG,
    SUN_STRENGTH_FACTOR,
    WORLD_STRENGTH_FACTOR,
    FabricPattern,
    ScenePlan,
    blanket_color,
    build_scene_plan,
    draw_look,
    elevation_deg,
)
from farm.scheduler.run_config import RunConfigError, effective_settings, parse_run_config

ARTIFACTS = ROOT / "test-artifacts" / "look"
VARIED = SceneSettings(look="varied")
#: Fields a look may change; every other field of the plan is the default look's.
LOOK_FIELDS = frozenset({"sun_direction", "sun_strength", "fabric", "world_strength"})

#: The spec whose digest was computed on the code before ``look`` existed (commit with
#: ``_STAGE_FIELDS`` only), and the digests it had then: of itself, of its render of
#: variant 2, of its simulation, and with the full-body blanket. Finished videos are
#: recognised by these; a change of any of them orphans every video made so far.
BASE = dict(
    dataset_root=Path("/data/3dpw"), smpl_dir=Path("/data/smpl"), split="test",
    sequence="downtown_walking_00", subject=0, start_frame=0, seed=12345,
    output_dir=Path("/out/job"),
)  # fmt: skip
DIGESTS = {
    "default": "5398ed797eddf87b",
    "render_v2": "68662d50078dcfc8",
    "simulate": "4265b20f9829ffe3",
    "full_body": "8384d92506b9c2fb",
}


def _specs(scene: SceneSettings | None = None) -> dict[str, JobSpec]:
    spec = JobSpec(**BASE) if scene is None else JobSpec(**BASE, scene=scene)
    track = Path("/t/x.npz")
    return {
        "default": spec,
        "render_v2": spec.for_stage(JobStage.RENDER, track, 2),
        "simulate": spec.for_stage(JobStage.SIMULATE, track),
        "full_body": JobSpec(**BASE, scene=SceneSettings.preset("full_body")),
    }


def test_the_default_look_keeps_every_digest_made_before_it() -> None:
    assert {k: s.digest() for k, s in _specs().items()} == DIGESTS
    # Naming the default explicitly is the default.
    assert JobSpec(**BASE, scene=SceneSettings(look="colour")).digest() == DIGESTS["default"]
    # The varied look is another video: another digest, stage by stage.
    varied = {k: s.digest() for k, s in _specs(VARIED).items() if k != "full_body"}
    assert not set(varied.values()) & set(DIGESTS.values())
    assert len(set(varied.values())) == 3
    # The spec itself records the look (meta.json), whatever the digest leaves out.
    assert json.loads(JobSpec(**BASE).model_dump_json())["scene"]["look"] == "colour"


# -- the plan ----------------------------------------------------------------------------


def _spec(tmp_path: Path, seed: int, scene: SceneSettings | None = None) -> JobSpec:
    return scene_plan_spec(tmp_path, seed=seed, **({"scene": scene} if scene else {}))


def _same(a: ScenePlan, b: ScenePlan, skip: frozenset[str] = frozenset()) -> bool:
    """Are the plans equal, field for field, but for the fields in ``skip``?"""
    return _fields_equal(dataclasses.replace(a, **{k: getattr(b, k) for k in skip}), b)


def test_the_default_look_is_todays_plan_for_every_seed(tmp_path: Path) -> None:
    inputs = scene_plan_inputs(tmp_path)
    for seed in (0, 5, 11, 2**31 - 1):
        plan = build_scene_plan(_spec(tmp_path, seed), inputs)
        assert plan.fabric == PLAIN and plan.world_strength == 1.0
        assert plan.color == blanket_color(seed)
        assert plan.sun_strength == SceneSettings().sun_strength
        sun = geometry.sun_direction(plan.axes, SceneSettings().sun_elevation_deg)
        assert np.array_equal(plan.sun_direction, sun)


def test_the_varied_look_changes_only_the_look_and_never_the_colour(tmp_path: Path) -> None:
    inputs = scene_plan_inputs(tmp_path)
    for seed in (0, 5, 11, 123456):
        colour = build_scene_plan(_spec(tmp_path, seed), inputs)
        varied = build_scene_plan(_spec(tmp_path, seed, VARIED), inputs)
        again = build_scene_plan(_spec(tmp_path, seed, VARIED), inputs)
        assert varied.color == colour.color == blanket_color(seed)
        assert _same(varied, again)  # deterministic per seed
        assert _same(varied, colour, skip=LOOK_FIELDS)  # placement, cloth, bodies: the same
        assert not np.array_equal(varied.sun_direction, colour.sun_direction)


def _axes() -> list[geometry.BedAxes]:
    """Bed axes in a few random orientations (the look must hold for any camera)."""
    rng = np.random.default_rng(3)
    out = []
    for _ in range(4):
        away = rng.normal(size=3)
        away /= np.linalg.norm(away)
        up = np.cross(away, rng.normal(size=3))
        up /= np.linalg.norm(up)
        out.append(geometry.BedAxes(origin=np.zeros(3), away=away, up=up, right=np.cross(away, up)))
    return out


def test_the_sun_stays_in_its_cone_above_the_bed_on_the_cameras_side() -> None:
    st = VARIED
    for axes in _axes():
        base = geometry.sun_direction(axes, st.sun_elevation_deg)
        angles, strengths, worlds = [], [], []
        for seed in range(400):
            look = draw_look(seed, st, axes)
            d = look.sun_direction
            assert np.linalg.norm(d) == pytest.approx(1.0)
            angles.append(np.rad2deg(np.arccos(np.clip(d @ base, -1.0, 1.0))))
            # Above the bed plane on the camera's side: the blanket's visible face is lit.
            assert elevation_deg(d, axes) >= SUN_MIN_ELEVATION_DEG - 1e-6
            assert float(d @ -axes.away) > 0.25
            strengths.append(look.sun_strength / st.sun_strength)
            worlds.append(look.world_strength)
            assert draw_look(seed, st, axes).fabric == look.fabric  # per seed
        assert max(angles) <= SUN_CONE_DEG + 1e-6 and max(angles) > 0.8 * SUN_CONE_DEG
        assert SUN_STRENGTH_FACTOR[0] <= min(strengths) < 0.7
        assert 1.3 < max(strengths) <= SUN_STRENGTH_FACTOR[1]
        assert WORLD_STRENGTH_FACTOR[0] <= min(worlds) and max(worlds) <= WORLD_STRENGTH_FACTOR[1]


def test_a_low_sun_is_never_pushed_below_the_settings_own_elevation() -> None:
    st = SceneSettings(look="varied", sun_elevation_deg=5.0)
    for axes in _axes():
        for seed in range(200):
            assert elevation_deg(draw_look(seed, st, axes).sun_direction, axes) >= 5.0 - 1e-6


def test_patterns_spread_over_every_kind_with_cloth_like_scales() -> None:
    axes = _axes()[0]
    fabrics = [draw_look(seed, VARIED, axes).fabric for seed in range(800)]
    kinds = [f.kind for f in fabrics]
    for kind in FABRIC_KINDS:  # each as likely: a quarter, give or take
        assert 0.17 < kinds.count(kind) / len(kinds) < 0.33, kind
    ranges = {"stripes": STRIPES_PER_M, "checks": CHECKS_PER_M, "heather": HEATHER_PER_M}
    for f in fabrics:
        if f.kind == "plain":
            assert f == PLAIN
            continue
        lo, hi = ranges[f.kind]
        assert lo <= f.per_m <= hi
        assert all(0.0 <= c <= 1.0 for c in f.second_color)
    stripes = [f for f in fabrics if f.kind == "stripes"]
    assert {f.axis for f in stripes} == {"width", "length"}
    assert min(f.per_m for f in stripes) < 5 and max(f.per_m for f in stripes) > 14
    # The second colour is drawn too, not one fixed partner per kind.
    assert len({f.second_color for f in fabrics if f.kind != "plain"}) > 500


def test_the_fabric_and_the_sun_are_drawn_apart_from_the_colour() -> None:
    """Neighbouring seeds, and a seed's colour, tell nothing about its look: the colour
    comes from ``default_rng(seed)``, the look from streams of its own."""
    axes = _axes()[0]
    seeds = range(600)
    ground = np.array([blanket_color(s) for s in seeds])
    fabrics = [draw_look(s, VARIED, axes).fabric for s in seeds]
    patterned = np.array([f.kind != "plain" for f in fabrics])
    # as likely patterned whether the colour is dark or light
    dark = ground.mean(axis=1) < 0.5
    assert abs(patterned[dark].mean() - patterned[~dark].mean()) < 0.12
    # the sun's draw does not follow the fabric's (its own stream)
    suns = np.array([draw_look(s, VARIED, axes).sun_direction @ axes.up for s in seeds])
    assert abs(suns[patterned].mean() - suns[~patterned].mean()) < 0.05


def test_the_settings_doc_names_the_plans_numbers() -> None:
    doc = SceneSettings.model_fields["look"].description or ""
    assert f"{SUN_CONE_DEG:g} degrees" in doc and f"{SUN_MIN_ELEVATION_DEG:g} degrees" in doc
    assert "x{:g}-{:g}".format(*SUN_STRENGTH_FACTOR) in doc
    assert "x{:g}-{:g}".format(*WORLD_STRENGTH_FACTOR) in doc
    for kind in FABRIC_KINDS:
        assert kind in doc


# -- the option: [scene] look, --look ----------------------------------------------------


def test_the_look_comes_from_the_scene_table_and_the_look_option(tmp_path: Path) -> None:
    cfg = parse_run_config('[scene]\nlook = "varied"\n')
    _, scene = effective_settings(cfg, profile="paper", blanket="paper")
    assert scene == VARIED
    _, scene = effective_settings(cfg, profile="paper", blanket="paper", scene={"look": "colour"})
    assert scene == SceneSettings()
    with pytest.raises(RunConfigError, match=r"scene\.look: expected 'colour' or 'varied'"):
        parse_run_config('[scene]\nlook = "tartan"\n', "run.toml")
    dirs = (tmp_path, tmp_path, tmp_path / "out")
    assert RunOptions(look="varied").run_settings(*dirs).scene.look == "varied"
    assert RunOptions().run_settings(*dirs).scene == SceneSettings()
    file = tmp_path / "run.toml"
    file.write_text('[scene]\nlook = "varied"\nsun_strength = 2.0\n')
    rs = RunOptions(config=file, look="colour").run_settings(*dirs)
    assert rs.scene == SceneSettings(sun_strength=2.0)  # the option over the file's key
    res = CliRunner().invoke(app, ["job", "--help"], env={"COLUMNS": "200"})
    assert "--look" in res.output and "colour|varied" in res.output


# -- with Blender ------------------------------------------------------------------------

#: Built in a Blender process of its own (bpy stays out of the test process): a posed
#: blanket of each fabric, its UV map and its material's nodes, as JSON.
_PROBE = """
import json, sys
import numpy as np
from blender_jobs import cloth, scene
from farm.contract import BlanketPlacement, ClothSettings
from farm.scene import geometry
from farm.scene.scene_plan import PLAIN, FabricPattern

scene.new_empty_scene()
col = scene.make_collections(__import__("bpy").context.scene)[scene.BLANKET]
place, cs = BlanketPlacement(width_m=1.5, length_m=1.2), ClothSettings(grid=4)
out = {}
fabrics = (
    PLAIN,
    FabricPattern("stripes", (0.1, 0.2, 0.3), 5.0, 0.3, "length"),
    FabricPattern("checks", (0.9, 0.9, 0.9), 4.0),
    FabricPattern("heather", (0.0, 0.0, 0.0), 40.0),
)
for fabric in fabrics:
    b = cloth.add_posed_blanket(col, place, cs, (0.5, 0.4, 0.3), fabric)
    me = b.obj.data
    verts, _ = geometry.grid_plane(cs.grid, place.width_m, place.length_m)
    # Posed elsewhere (as a render from a track does): the UVs stay the flat grid's.
    cloth.set_blanket_vertices(b, verts @ np.diag([1.0, 0.5, 1.0]) + [0.0, 0.0, 0.3])
    uv_error = None
    if cloth.UV_MAP in me.uv_layers:
        uv = np.array([d.uv[:] for d in me.uv_layers[cloth.UV_MAP].data])
        corners = np.array([lp.vertex_index for lp in me.loops])
        want = np.column_stack([verts[:, 0] / 1.5 + 0.5, verts[:, 1] / 1.2 + 0.5])[corners]
        uv_error = float(np.abs(uv - want).max())
    mat = me.materials[0]
    bsdf = mat.node_tree.nodes["Principled BSDF"]
    out[fabric.kind] = {
        "uv_layers": len(me.uv_layers),
        "uv_error": uv_error,
        "nodes": sorted(n.bl_idname for n in mat.node_tree.nodes),
        "base_linked": bsdf.inputs["Base Color"].is_linked,
        "alpha_linked": bsdf.inputs["Alpha"].is_linked,
        "alpha": float(bsdf.inputs["Alpha"].default_value),
    }
json.dump(out, sys.stdout)
"""


@pytest.mark.blender
def test_each_fabric_is_a_uv_pattern_into_base_color_only() -> None:
    res = subprocess.run(
        [sys.executable, "-c", _PROBE], capture_output=True, text=True, cwd=ROOT, timeout=120
    )
    assert res.returncode == 0, res.stderr[-2000:]
    got = json.loads(res.stdout.strip().splitlines()[-1])
    # The paper's blanket, node for node and without a UV layer, for a plain fabric.
    assert got["plain"]["nodes"] == ["ShaderNodeBsdfPrincipled", "ShaderNodeOutputMaterial"]
    assert not got["plain"]["base_linked"] and got["plain"]["uv_layers"] == 0
    for kind, g in got.items():
        assert not g["alpha_linked"] and g["alpha"] == 1.0, kind  # the mask is geometry only
        if kind != "plain":
            assert g["uv_layers"] == 1 and g["uv_error"] < 1e-6, kind  # the flat grid's UVs
            assert g["base_linked"], kind
            assert "ShaderNodeUVMap" in g["nodes"] and "ShaderNodeMix" in g["nodes"], kind
    assert "ShaderNodeTexNoise" in got["heather"]["nodes"]


PAIR = "courtyard_pair_00"
SEED = 7
FRAMES = 2


def _first_variant(want: Callable[[FabricPattern], bool]) -> int:
    """The first variant of :data:`SEED` whose drawn fabric ``want`` accepts."""
    axes = _axes()[0]  # the fabric does not depend on the axes
    for k in range(1, 100):
        if want(draw_look(variant_seed(SEED, k), VARIED, axes).fabric):
            return k
    raise AssertionError("no such variant")  # pragma: no cover


def _job(sample_root, out: Path, *extra: str) -> None:
    """``farm job`` of :data:`SEED` with the varied look (grid 16, full scale) into ``out``."""
    args = ["--frames", str(FRAMES), "--grid", "16", "--scale", "1.0", "--seed", str(SEED)]
    farm_job_on_pair(sample_root, out, *args, "--look", "varied", *extra)


def _interior_edges(image: np.ndarray, inside: np.ndarray) -> float:
    """Mean |Laplacian| of the grey image well inside the blanket: the folds' shading
    is smooth, a pattern's edges are not."""
    grey = cv2.cvtColor(image.astype(np.uint8), cv2.COLOR_BGR2GRAY)
    lap = np.abs(cv2.Laplacian(grey, cv2.CV_64F))
    core = cv2.erode(inside.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    return float(lap[core].mean())


@pytest.mark.blender
def test_two_variants_of_one_track_share_the_blanket_not_the_look(
    sample_root, tmp_path: Path
) -> None:
    plain = _first_variant(lambda f: f.kind == "plain")
    checks = _first_variant(lambda f: f.kind == "checks")
    out = tmp_path / "out"
    _job(sample_root, out, "--stage", "simulate")
    for k in (plain, checks):
        _job(sample_root, out, "--stage", "render", "--variant", str(k))
    seq = out / "test" / PAIR
    name = f"{PAIR}_s0_f00000"
    strip = []
    for frame in range(FRAMES):
        img = f"image_{frame:05d}"
        a, b = (
            cv2.imread(str(seq / f"{name}_v{k}" / f"{img}.jpg")).astype(float)
            for k in (plain, checks)
        )
        ma, mb = (
            cv2.imread(str(seq / f"{name}_v{k}" / "masks" / f"{img}.png"), 0)
            for k in (plain, checks)
        )
        # The same blanket: one cloth track, and the pattern never reaches the alpha
        # (only the edge pixels' sampling noise differs between the two seeds).
        inside, other = ma > 127, mb > 127
        assert inside.sum() > 2000
        assert (inside & other).sum() / (inside | other).sum() > 0.99
        assert np.abs(ma.astype(float) - mb).mean() < 0.5
        # Another look inside it, and a pattern where one was drawn.
        assert np.abs(a[inside] - b[inside]).mean() > 10
        assert _interior_edges(b, inside) > 3 * _interior_edges(a, inside)
        assert np.abs(a[~(inside | other)] - b[~(inside | other)]).mean() < 1  # the video
        strip.append(np.concatenate([a, b], axis=1))
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    sheet = np.concatenate(strip, axis=0).astype(np.uint8)
    sheet = cv2.resize(sheet, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
    assert cv2.imwrite(str(ARTIFACTS / "variants_plain_vs_checks.png"), sheet)
