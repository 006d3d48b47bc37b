"""A run's settings in a file: ``--config run.toml`` of ``farm run``, ``submit`` and ``job``.

One TOML table per model of :mod:`farm.contract` (``[scene]``, ``[blanket]``,
``[cloth]``, ``[render]``), validated by those models; an unknown key or a refused value
is a :class:`RunConfigError` naming the file and the key path. ``examples/run.toml`` is
this module's output (``python -m farm.scheduler.run_config``), kept equal by a test
(ARCHITECTURE.md, "Run options").
"""

from __future__ import annotations

import difflib
import json
import math
import sys
import textwrap
import tomllib
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

from annotated_types import Ge, Gt, Le, Lt
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo

from farm.contract import (
    BLANKET_PRESETS,
    RENDER_PROFILES,
    BlanketPlacement,
    ClothSettings,
    RenderProfile,
    SceneSettings,
)
from farm.errors import SettingsError
from farm.scheduler.plan import RunSettings

#: The file's tables, in the file's order, and the model each one holds.
TABLES: dict[str, type[BaseModel]] = {
    "scene": SceneSettings,
    "blanket": BlanketPlacement,
    "cloth": ClothSettings,
    "render": RenderProfile,
}
#: SceneSettings fields that are tables of their own rather than keys of ``[scene]``.
SCENE_TABLES = ("blanket", "cloth")


def table_fields(table: str) -> dict[str, FieldInfo]:
    """The keys of one table: its model's fields, in declaration order."""
    fields = dict(TABLES[table].model_fields)
    if table == "scene":
        for name in SCENE_TABLES:
            del fields[name]
    return fields


class RunConfigError(SettingsError):
    """A run config file that cannot be used: names the file and the key path."""

    def __init__(self, file: str | Path, key: str | None, problem: str):
        self.file = str(file)
        self.key = key
        self.problem = problem
        super().__init__(f"{self.file}: {key}: {problem}" if key else f"{self.file}: {problem}")


@dataclass(frozen=True)
class RunConfig:
    """One run config file, read and validated.

    ``keys`` is what the file sets, table by table (its tables and keys only); the
    models are each table laid over its defaults, None for a table the file lacks.
    """

    path: Path
    keys: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    scene: Mapping[str, Any] = field(default_factory=dict)  # [scene]'s keys, validated
    blanket: BlanketPlacement | None = None
    cloth: ClothSettings | None = None
    render: RenderProfile | None = None


def _key_path(table: str, loc: tuple[int | str, ...]) -> str:
    path = table
    for part in loc:
        path += f"[{part}]" if isinstance(part, int) else f".{part}"
    return path


def _problem(err: Mapping[str, Any]) -> str:
    msg = str(err["msg"])
    if msg.startswith("Input should be "):
        what = msg.removeprefix("Input should be ")
        if what.startswith(("greater", "less")):
            what = "a number " + what
        msg = f"expected {what}"
    elif msg.startswith("Value error, "):
        msg = msg.removeprefix("Value error, ")
    else:
        msg = msg[:1].lower() + msg[1:]
    return f"{msg}, got {err['input']!r}" if "input" in err else msg


def _validate(path: Path, table: str, model: type[BaseModel], data: Mapping[str, Any]) -> Any:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
        first = errors[0]
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise RunConfigError(path, _key_path(table, first["loc"]), _problem(first) + more) from None


def _unknown_key(path: Path, table: str, key: str) -> RunConfigError:
    known = list(table_fields(table))
    if table == "scene" and key in SCENE_TABLES:
        return RunConfigError(
            path, f"scene.{key}", f"the {key} settings are a table of their own: write [{key}]"
        )
    close = difflib.get_close_matches(key, known, n=1)
    hint = f"did you mean {close[0]!r}? " if close else ""
    return RunConfigError(
        path, f"{table}.{key}", f"unknown key; {hint}[{table}] takes {', '.join(known)}"
    )


def _unknown_table(path: Path, name: str, value: object) -> RunConfigError:
    tables = ", ".join(f"[{t}]" for t in TABLES)
    owners = [t for t in TABLES if name in table_fields(t)]
    if owners:
        return RunConfigError(
            path,
            name,
            f"a key outside any table: write it under [{owners[0]}] ({owners[0]}.{name})",
        )
    close = difflib.get_close_matches(name, list(TABLES), n=1)
    hint = f"did you mean [{close[0]}]? " if close else ""
    what = "table" if isinstance(value, dict) else "key"
    return RunConfigError(path, name, f"unknown {what}; {hint}the file's tables are {tables}")


def _unknown_profile(path: Path, name: str) -> RunConfigError:
    """``[render] name`` that is not a preset: refused like ``--profile`` is."""
    close = difflib.get_close_matches(name, list(RENDER_PROFILES), n=1)
    hint = f"did you mean {close[0]!r}? " if close else ""
    return RunConfigError(
        path,
        "render.name",
        f"unknown render profile {name!r}; {hint}choose one of {', '.join(RENDER_PROFILES)}",
    )


def parse_run_config(text: str, path: Path | str = "<run config>") -> RunConfig:
    """Validate a run config's text (``path`` names it in errors)."""
    path = Path(path)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RunConfigError(path, None, f"not valid TOML: {exc}") from None
    keys: dict[str, dict[str, Any]] = {}
    for name, value in doc.items():
        if name not in TABLES:
            raise _unknown_table(path, name, value)
        if not isinstance(value, dict):
            raise RunConfigError(
                path, name, f"expected the table [{name}], got the value {value!r}"
            )
        known = table_fields(name)
        for key in value:
            if key not in known:
                raise _unknown_key(path, name, key)
        keys[name] = dict(value)

    scene_keys = keys.get("scene", {})
    scene: dict[str, Any] = {}
    if scene_keys:
        checked = _validate(path, "scene", SceneSettings, scene_keys)
        scene = {k: getattr(checked, k) for k in scene_keys}
    blanket = cloth = render = None
    if "blanket" in keys:
        blanket = _validate(path, "blanket", BlanketPlacement, keys["blanket"])
    if "cloth" in keys:
        cloth = _validate(path, "cloth", ClothSettings, keys["cloth"])
    if "render" in keys:
        table = keys["render"]
        name = table.get("name")
        if isinstance(name, str) and name not in RENDER_PROFILES:
            raise _unknown_profile(path, name)
        base = RENDER_PROFILES[name] if isinstance(name, str) else None
        data = {**base.model_dump(), **table} if base is not None else table
        render = _validate(path, "render", RenderProfile, data)
    return RunConfig(path=path, keys=keys, scene=scene, blanket=blanket, cloth=cloth, render=render)


def load_run_config(path: Path | str) -> RunConfig:
    """Read and validate a run config file (``--config``)."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise RunConfigError(path, None, "no such file") from None
    except IsADirectoryError:
        raise RunConfigError(path, None, "is a directory, not a TOML file") from None
    except UnicodeDecodeError as exc:
        raise RunConfigError(path, None, f"not valid TOML: not UTF-8 ({exc.reason})") from None
    except OSError as exc:
        raise RunConfigError(path, None, f"cannot be read: {exc.strerror or exc}") from None
    return parse_run_config(text, path)


def effective_settings(
    config: RunConfig | None,
    *,
    profile: str,
    blanket: str,
    given: Collection[str] = (),
    render: Mapping[str, Any] | None = None,
    cloth: Mapping[str, Any] | None = None,
    scene: Mapping[str, Any] | None = None,
) -> tuple[RenderProfile, SceneSettings]:
    """The render profile and scene of a run: the command line over the file over the
    defaults.

    ``profile`` and ``blanket`` are preset names (``--profile``, ``--blanket``);
    ``given`` says which of the two the command line named: a given one replaces the
    file's table, one not given is used only where the file has no such table.
    ``render``, ``cloth`` and ``scene`` are the command line's single keys
    (``max_samples``, ``grid``, ``look``, ...), which replace the file's.
    """
    cfg = config or RunConfig(path=Path("."))
    try:
        if cfg.render is not None and "profile" not in given:
            prof = cfg.render
        else:
            prof = RenderProfile.named(profile)
        if cfg.blanket is not None and "blanket" not in given:
            placement = cfg.blanket
        else:
            placement = SceneSettings.preset(blanket).blanket
    except ValueError as exc:
        raise SettingsError(str(exc)) from None
    if render:
        prof = RenderProfile.model_validate({**prof.model_dump(), **render})
    cloth_settings = cfg.cloth if cfg.cloth is not None else ClothSettings()
    if cloth:
        cloth_settings = ClothSettings.model_validate({**cloth_settings.model_dump(), **cloth})
    return prof, SceneSettings.model_validate(
        {**cfg.scene, **(scene or {}), "blanket": placement, "cloth": cloth_settings}
    )


# -- the same layout out of a run's settings ---------------------------------------------


def settings_tables(run: RunSettings | tuple[RenderProfile, SceneSettings]) -> dict[str, dict]:
    """A run's effective scene, blanket, cloth and render settings in the file's layout,
    JSON-ready (``{"scene": {...}, "blanket": {...}, "cloth": {...}, "render": {...}}``):
    what ``farm status --json`` and the dashboard show for a run (``Ledger.get_run``)."""
    profile, scene = (run.profile, run.scene) if isinstance(run, RunSettings) else run
    s = scene.model_dump(mode="json")
    return {
        "scene": {k: s[k] for k in table_fields("scene")},
        "blanket": s["blanket"],
        "cloth": s["cloth"],
        "render": profile.model_dump(mode="json"),
    }


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        return repr(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML spelling for {v!r}")


def _kind(info: FieldInfo) -> str:
    """A field's type and bounds, as a comment: ``int, >= 2, <= 400``."""
    ann = info.annotation
    names = {bool: "true or false", int: "integer", float: "number", str: "string"}
    if get_origin(ann) is Literal:
        return "one of: " + ", ".join(_toml_value(a) for a in get_args(ann))
    if get_origin(ann) is tuple:
        items = [names.get(a, getattr(a, "__name__", str(a))) for a in get_args(ann)]
        kind = f"array of {len(items)} {items[0]}s" if len(set(items)) == 1 else "array"
    else:
        kind = names.get(ann, getattr(ann, "__name__", str(ann)))  # type: ignore[arg-type]
    ops = {Ge: (">=", "ge"), Gt: (">", "gt"), Le: ("<=", "le"), Lt: ("<", "lt")}
    for m in info.metadata:
        for cls, (op, attr) in ops.items():
            if isinstance(m, cls):
                kind += f", {op} {getattr(m, attr)}"
    return kind


def _comment(text: str, width: int = 88) -> list[str]:
    text = " ".join(text.replace("``", "`").split())
    return textwrap.wrap(text, width - 2, initial_indent="# ", subsequent_indent="# ")


HEADER = """\
# A run's settings: farm run / farm submit / farm job --config run.toml
#
# Every table and key is optional: a key left out keeps its default, which is the
# value written here. Each table is one model of farm/contract/ and takes exactly
# its fields; an unknown table or key, or a value out of range, is refused with the
# file, the key and what was expected.
#
# The command line overrides the file, where given: --profile and --blanket
# replace the whole [render] and [blanket] table with that preset; --grid, --settle,
# --settle-max (cloth), --scale, --samples (render) and --look (scene) replace one
# key each.
# Run-level choices (--run, --frames, --window, --split, --sequence) stay on
# the command line. The settings a run got are recorded with it in the ledger.
#
# Generated by `python -m farm.scheduler.run_config`; tests/test_run_config.py checks
# that this file matches the models.
"""

TABLE_NOTES = {
    "scene": "The scene around one subject (farm.contract.SceneSettings).",
    "blanket": (
        "Blanket size and where it starts (farm.contract.BlanketPlacement). The defaults"
        " are the `paper` preset; the other presets of --blanket: "
        + "; ".join(
            f"`{name}` "
            + ", ".join(f"{k} = {v}" for k, v in p.model_dump().items() if k in p.model_fields_set)
            for name, p in BLANKET_PRESETS.items()
            if name != "paper"
        )
        + "."
    ),
    "cloth": "Cloth simulation of the blanket (farm.contract.ClothSettings).",
    "render": (
        "Cycles settings (farm.contract.RenderProfile). When `name` is a preset"
        f" ({', '.join(RENDER_PROFILES)}), that preset's values fill the keys this table"
        " leaves out; any other name is refused."
    ),
}


def dump_run_config(run: RunSettings | tuple[RenderProfile, SceneSettings] | None = None) -> str:
    """A run config file that gives exactly these settings (default: the defaults),
    with every key, each key's documentation above it."""
    tables = settings_tables(run if run is not None else (RenderProfile(), SceneSettings()))
    lines: list[str] = HEADER.splitlines()
    for table, values in tables.items():
        lines.append("")
        lines += _comment(TABLE_NOTES[table])
        lines.append(f"[{table}]")
        for key, info in table_fields(table).items():
            lines.append("")
            if info.description:
                lines += _comment(info.description)
            lines.append(f"# ({_kind(info)})")
            lines.append(f"{key} = {_toml_value(values[key])}")
    return "\n".join(lines) + "\n"


__all__ = [
    "TABLES",
    "RunConfig",
    "RunConfigError",
    "dump_run_config",
    "effective_settings",
    "load_run_config",
    "parse_run_config",
    "settings_tables",
    "table_fields",
]


if __name__ == "__main__":
    sys.stdout.write(dump_run_config())
