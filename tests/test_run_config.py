"""``--config run.toml``: a run's scene, blanket, cloth and render settings in a file.

- examples/run.toml is the generated file, its tables and keys are the models' fields
  and its values their defaults;
- any settings written out and read back are the same settings;
- unknown tables and keys, bad values and broken files are refused in one line that
  names the file and the key path;
- the file overrides the defaults, the options given on the command line (click's
  parameter source, not a comparison with the default) override the file;
- ``farm submit --config`` records the effective settings as the run's settings in a
  real Redis ledger; ``farm job --config`` renders a real video whose ``meta.json``
  holds them.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
import typer
from farm_testing import ROOT
from pydantic import BaseModel
from typer.testing import CliRunner

from farm.cli import app
from farm.cli.run_options import JOB_OPTIONS, RunOptions, with_run_options
from farm.contract import (
    BLANKET_PRESETS,
    DEFAULT_PROFILE,
    BlanketPlacement,
    ClothSettings,
    RenderProfile,
    SceneSettings,
)
from farm.errors import FarmError
from farm.scheduler.run_config import (
    TABLES,
    RunConfigError,
    dump_run_config,
    effective_settings,
    load_run_config,
    parse_run_config,
    settings_tables,
)

EXAMPLE = ROOT / "examples" / "run.toml"
PAIR = "courtyard_pair_00"

#: A file that sets a few keys of every table (cheap enough for a real Blender job).
TINY = """\
[scene]
falloff_threshold_m = 0.2
sun_strength = 2.5
bed_size_m = [3.0, 3.5, 0.3]

[blanket]
center_up = -0.25

[cloth]
grid = 10
settle_frames = 2
settle_max_frames = 2
quality_steps = 3
collision_steps = 2

[render]
name = "fast"
max_samples = 4
denoise = false
resolution_scale = 0.5
"""


def _write(tmp_path: Path, text: str, name: str = "run.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _own_fields(model: type[BaseModel]) -> list[str]:
    """A model's fields less the ones that are models themselves (their own tables)."""
    return [
        name
        for name, info in model.model_fields.items()
        if not (isinstance(info.annotation, type) and issubclass(info.annotation, BaseModel))
    ]


# -- the example file --------------------------------------------------------------------


def test_example_file_is_the_generated_one() -> None:
    """Regenerate with ``python -m farm.scheduler.run_config > examples/run.toml``."""
    assert EXAMPLE.read_text() == dump_run_config(), (
        "examples/run.toml is out of date: python -m farm.scheduler.run_config > examples/run.toml"
    )


def test_example_file_has_every_field_with_its_default() -> None:
    doc = tomllib.loads(EXAMPLE.read_text())
    models = {
        "scene": SceneSettings(),
        "blanket": BlanketPlacement(),
        "cloth": ClothSettings(),
        "render": RenderProfile(),
    }
    assert list(doc) == list(models) == list(TABLES)
    # SceneSettings' nested models are exactly the other two scene tables.
    nested = set(SceneSettings.model_fields) - set(_own_fields(SceneSettings))
    assert nested == {"blanket", "cloth"}
    for table, default in models.items():
        assert list(doc[table]) == _own_fields(type(default)), table
        dumped = default.model_dump(mode="json")
        for key, value in doc[table].items():
            want = dumped[key]
            assert value == (list(want) if isinstance(want, tuple) else want), f"{table}.{key}"
    # Read as a config, it is the defaults.
    assert effective_settings(load_run_config(EXAMPLE), profile="paper", blanket="paper") == (
        RenderProfile(),
        SceneSettings(),
    )


def test_written_settings_read_back_the_same() -> None:
    profile = RenderProfile.named("fast").model_copy(
        update={"max_samples": 7, "resolution_scale": 0.3}
    )
    scene = SceneSettings(
        bed_axes="camera_ray",
        bed_size_m=(2.0, 2.5, 0.2),
        blanket=BLANKET_PRESETS["full_body"],
        cloth=ClothSettings(grid=9, self_collision=True, settle_frames=3),
        sun_elevation_deg=-10.5,
    )
    text = dump_run_config((profile, scene))
    cfg = parse_run_config(text)
    assert effective_settings(cfg, profile="paper", blanket="paper") == (profile, scene)
    assert settings_tables((profile, scene)) == {
        t: {k: list(v) if isinstance(v, tuple) else v for k, v in keys.items()}
        for t, keys in cfg.keys.items()
    }


# -- refused files -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "key", "words"),
    [
        ("[cloth]\ngird = 3\n", "cloth.gird", ["unknown key", "did you mean 'grid'"]),
        ("[render]\nsamples = 3\n", "render.samples", ["unknown key", "max_samples"]),
        ("[rendr]\nmax_samples = 3\n", "rendr", ["unknown table", "[render]"]),
        ("grid = 12\n", "grid", ["outside any table", "[cloth]"]),
        ("[scene.cloth]\ngrid = 12\n", "scene.cloth", ["table of their own", "[cloth]"]),
        ("render = 3\n", "render", ["expected the table [render]"]),
        ("[render]\nmax_samples = 0\n", "render.max_samples", ["greater than or equal to 1"]),
        ("[cloth]\ngrid = 'many'\n", "cloth.grid", ["expected a valid integer", "'many'"]),
        ("[scene]\nbed_axes = 'up'\n", "scene.bed_axes", ["'camera_ray'", "got 'up'"]),
        ("[scene]\nbed_size_m = [1.0, 'x', 0.3]\n", "scene.bed_size_m[1]", ["number"]),
        ("[render]\nname = 5\n", "render.name", ["valid string"]),
        (
            "[render]\nname = 'fats'\n",
            "render.name",
            ["unknown render profile 'fats'", "did you mean 'fast'", "paper, fast"],
        ),
        ("[cloth]\ngrid = 12\n[cloth]\n", None, ["not valid TOML"]),
    ],
)
def test_a_bad_file_is_refused_in_one_line_naming_file_and_key(
    tmp_path: Path, text: str, key: str | None, words: list[str]
) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(RunConfigError) as exc:
        load_run_config(path)
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: ")
    assert exc.value.key == key
    if key is not None:
        assert msg.startswith(f"{path}: {key}: ")
    for word in words:
        assert word in msg, msg
    assert isinstance(exc.value, FarmError)  # what the commands catch and print


def test_missing_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(RunConfigError, match="nope.toml: no such file"):
        load_run_config(tmp_path / "nope.toml")


def test_farm_run_refuses_an_unknown_key_before_anything_starts(tmp_path: Path) -> None:
    path = _write(tmp_path, "[cloth]\ngrid = 12\nsettle = 3\n")
    out = tmp_path / "out"
    res = CliRunner().invoke(
        app,
        ["run", str(tmp_path), "--smpl", str(tmp_path), "--out", str(out), "--config", str(path)],
        env={"COLUMNS": "400"},
    )
    assert res.exit_code == 2, res.output
    assert f"{path}: cloth.settle: unknown key" in res.output
    assert not out.exists()  # no Redis, no output root


# -- precedence: command line over file over defaults ---------------------------------


def _dirs(tmp_path: Path) -> tuple[Path, Path, Path]:
    data, smpl = tmp_path / "data", tmp_path / "smpl"
    data.mkdir(exist_ok=True)
    smpl.mkdir(exist_ok=True)
    return data, smpl, tmp_path / "out"


def test_the_file_overrides_the_defaults(tmp_path: Path) -> None:
    cfg = _write(tmp_path, TINY)
    rs = RunOptions(config=cfg).run_settings(*_dirs(tmp_path))
    fast = RenderProfile.named("fast")
    # [render] name = "fast": the fast profile fills the keys the file leaves out.
    assert rs.profile == fast.model_copy(
        update={"max_samples": 4, "denoise": False, "resolution_scale": 0.5}
    )
    assert rs.scene == SceneSettings(
        falloff_threshold_m=0.2,
        sun_strength=2.5,
        bed_size_m=(3.0, 3.5, 0.3),
        blanket=BlanketPlacement(center_up=-0.25),
        cloth=ClothSettings(
            grid=10, settle_frames=2, settle_max_frames=2, quality_steps=3, collision_steps=2
        ),
    )
    # A partial table keeps the other defaults; no table keeps the preset.
    only = _write(tmp_path, "[cloth]\ngrid = 30\n", "only.toml")
    rs = RunOptions(config=only).run_settings(*_dirs(tmp_path))
    assert rs.scene == SceneSettings(cloth=ClothSettings(grid=30))
    assert rs.profile == RenderProfile.named(DEFAULT_PROFILE)  # no --profile: the default


def _capture(options=None) -> tuple[typer.Typer, list[RunOptions]]:
    """A one-command app with the run options, recording what it was handed."""
    seen: list[RunOptions] = []
    capture = typer.Typer()

    @capture.command()
    @(with_run_options(options) if options is not None else with_run_options())
    def main(*, opts: RunOptions) -> None:
        seen.append(opts)

    return capture, seen


def test_options_given_on_the_command_line_override_the_file(tmp_path: Path) -> None:
    cfg = _write(tmp_path, TINY)
    dirs = _dirs(tmp_path)
    capture, seen = _capture()

    def settings(*args: str):
        res = CliRunner().invoke(capture, ["--config", str(cfg), *args])
        assert res.exit_code == 0, res.output
        return seen[-1], seen[-1].run_settings(*dirs)

    opts, rs = settings()
    assert opts.given == {"config"}
    assert rs.profile.name == "fast" and rs.profile.max_samples == 4
    # One key each: the rest of the file's table stays.
    opts, rs = settings("--grid", "20", "--samples", "9", "--settle-max", "5")
    assert opts.given == {"config", "grid", "samples", "settle_max"}
    assert rs.scene.cloth.grid == 20 and rs.scene.cloth.settle_max_frames == 5
    assert rs.scene.cloth.quality_steps == 3 and rs.scene.cloth.settle_frames == 2
    assert rs.profile.max_samples == 9 and rs.profile.resolution_scale == 0.5
    assert rs.profile.name == "fast" and rs.profile.denoise is False
    # --profile given, even as its default value, replaces the file's [render].
    opts, rs = settings("--profile", "paper")
    assert "profile" in opts.given
    assert rs.profile == RenderProfile()
    assert rs.scene.cloth.grid == 10  # the other tables are still the file's
    opts, rs = settings("--profile", "paper", "--scale", "0.25")
    assert rs.profile == RenderProfile(resolution_scale=0.25)
    # --blanket given replaces [blanket] with the preset, even the default one.
    _, rs = settings("--blanket", "paper")
    assert rs.scene.blanket == BlanketPlacement()
    _, rs = settings("--blanket", "full_body")
    assert rs.scene.blanket == BLANKET_PRESETS["full_body"]
    assert rs.scene.falloff_threshold_m == 0.2
    # Without --config the options mean what they always did.
    res = CliRunner().invoke(capture, ["--profile", "fast", "--grid", "20"])
    assert res.exit_code == 0, res.output
    rs = seen[-1].run_settings(*dirs)
    assert rs.profile == RenderProfile.named("fast")
    assert rs.scene == SceneSettings(cloth=ClothSettings(grid=20))


def test_farm_jobs_blanket_counts_as_given(tmp_path: Path) -> None:
    """``farm job``'s --blanket given replaces the file's [blanket] table."""
    cfg = _write(tmp_path, "[blanket]\nwidth_m = 1.0\n")
    capture, seen = _capture(JOB_OPTIONS)
    dirs = _dirs(tmp_path)
    res = CliRunner().invoke(capture, ["--config", str(cfg)])
    assert res.exit_code == 0, res.output
    assert seen[-1].run_settings(*dirs).scene.blanket == BlanketPlacement(width_m=1.0)
    res = CliRunner().invoke(capture, ["--config", str(cfg), "--blanket", "paper"])
    assert res.exit_code == 0, res.output
    assert seen[-1].given == {"config", "blanket"}
    assert seen[-1].run_settings(*dirs).scene.blanket == BlanketPlacement()


def test_options_built_in_code_count_their_non_default_values(tmp_path: Path) -> None:
    """The demo and tests build RunOptions without a command line."""
    cfg = _write(tmp_path, TINY)
    rs = RunOptions(config=cfg, profile=DEFAULT_PROFILE, grid=12).run_settings(*_dirs(tmp_path))
    assert rs.profile.name == "fast"  # the default profile: the file's [render] stays
    assert rs.scene.cloth.grid == 12
    rs = RunOptions(config=cfg, profile="paper").run_settings(*_dirs(tmp_path))
    assert rs.profile == RenderProfile.named("paper")  # not the default: it replaces the file's
    rs = RunOptions(config=cfg, blanket="full_body").run_settings(*_dirs(tmp_path))
    assert rs.scene.blanket == BLANKET_PRESETS["full_body"]


# -- farm submit: the ledger's run settings ---------------------------------------------


@pytest.mark.redis
def test_farm_submit_config_is_recorded_as_the_runs_settings(
    server, sample_root, tmp_path: Path
) -> None:
    from farm.scheduler.ledger import Ledger
    from farm.settings import FarmSettings

    cfg = _write(tmp_path, TINY)
    out = tmp_path / "out"
    args = [
        "submit", str(sample_root.dataset_root), "--smpl", str(sample_root.smpl_dir),
        "--out", str(out), "--redis", server.url, "--run", "cfg", "--frames", "2",
        "--config", str(cfg), "--grid", "16", "--samples", "8",
    ]  # fmt: skip
    res = CliRunner().invoke(app, args, env={"COLUMNS": "220"})
    assert res.exit_code == 0, res.output
    assert "run cfg:" in res.output
    client = server.client()
    try:
        rs = Ledger(client, FarmSettings()).get_run("cfg")
    finally:
        client.close()
    assert rs is not None
    file_profile, file_scene = effective_settings(
        load_run_config(cfg), profile="paper", blanket="paper"
    )
    assert rs.profile == file_profile.model_copy(update={"max_samples": 8})
    assert rs.scene == file_scene.model_copy(
        update={"cloth": file_scene.cloth.model_copy(update={"grid": 16})}
    )
    assert rs.frame_limit == 2
    # In the file's layout: every key the file set, except the two given on the command
    # line, is the file's value.
    tables = settings_tables(rs)
    for table, keys in tomllib.loads(TINY).items():
        for key, value in keys.items():
            if (table, key) in {("cloth", "grid"), ("render", "max_samples")}:
                continue
            assert tables[table][key] == value, f"{table}.{key}"
    assert tables["cloth"]["grid"] == 16 and tables["render"]["max_samples"] == 8
    # The same submission again is the same run; the file changed is another run.
    again = CliRunner().invoke(app, args, env={"COLUMNS": "220"})
    assert again.exit_code == 0 and "already existed" in again.output, again.output
    cfg.write_text(TINY.replace("sun_strength = 2.5", "sun_strength = 2.0"))
    other = CliRunner().invoke(app, args, env={"COLUMNS": "220"})
    assert other.exit_code == 3 and "already exists with other settings" in other.output


# -- farm job: the file's settings in a real video's meta.json -------------------------


@pytest.mark.blender
def test_farm_job_config_settings_are_in_the_videos_meta_json(sample_root, tmp_path: Path) -> None:
    from farm.storage.layout import read_manifest

    cfg = _write(tmp_path, TINY)
    out = tmp_path / "out"
    args = [
        "job", str(sample_root.dataset_root), "--smpl", str(sample_root.smpl_dir),
        "--sequence", PAIR, "--out", str(out), "--frames", "1",
        "--config", str(cfg), "--scale", "0.25",
    ]  # fmt: skip
    res = CliRunner().invoke(app, args, env={"COLUMNS": "220"})
    assert res.exit_code == 0, res.output
    video = out / "test" / PAIR / f"{PAIR}_s0_f00000"
    spec = read_manifest(video).spec  # meta.json
    profile, scene = effective_settings(
        load_run_config(cfg), profile="paper", blanket="paper", render={"resolution_scale": 0.25}
    )
    assert spec.profile == profile and spec.scene == scene
    tables = settings_tables((spec.profile, spec.scene))
    for table, keys in tomllib.loads(TINY).items():
        for key, value in keys.items():
            want = 0.25 if (table, key) == ("render", "resolution_scale") else value
            assert tables[table][key] == want, f"{table}.{key}"
