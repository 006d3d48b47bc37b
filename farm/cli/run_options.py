"""The run options of ``farm run``, ``farm submit`` and ``farm job``, declared once.

:class:`RunOptions` carries the Typer option types, :func:`with_run_options` hands a
command all of them as one argument, and :meth:`RunOptions.run_settings` is the one
translation into :class:`~farm.scheduler.plan.RunSettings`, so the three commands'
flags and settings cannot drift apart (ARCHITECTURE.md, "Run options").
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar, get_args, get_type_hints

import typer

from farm.contract import (
    BLANKET_PRESETS,
    DEFAULT_PROFILE,
    RENDER_PROFILES,
    SPLITS,
    RenderDevice,
    RenderProfile,
    SceneSettings,
)
from farm.errors import SettingsError
from farm.scheduler.plan import RunSettings
from farm.scheduler.run_config import effective_settings, load_run_config
from farm.storage.roots import normalize_location

# -- the option types -------------------------------------------------------------------
# ``farm run`` and ``farm submit`` use these as they are (the fields of RunOptions).

#: The values of the choice options, from the code's own tables (a Literal of them:
#: Typer makes it a choice; the value stays the plain name the planner takes).
ProfileName = Literal[tuple(RENDER_PROFILES)]  # type: ignore[valid-type]
BlanketName = Literal[tuple(BLANKET_PRESETS)]  # type: ignore[valid-type]
SplitName = Literal[tuple(SPLITS)]  # type: ignore[valid-type]
#: ``--look``'s values: those of ``SceneSettings.look`` itself.
LookName = Literal[get_args(SceneSettings.model_fields["look"].annotation)]  # type: ignore[valid-type]
#: The repeatable ``--split``'s values: Typer takes a list of an Enum, not of a Literal.
SplitChoice = StrEnum("SplitChoice", {s: s for s in SPLITS})

Smpl = Annotated[Path, typer.Option("--smpl", help="Folder with the SMPL model files.")]
RunName = Annotated[str, typer.Option("--run", help="Run name (ids, seeds and ledger keys).")]


def _profile_help() -> str:
    """The profiles, each with what sets it apart, from :data:`RENDER_PROFILES`."""

    def about(p: RenderProfile) -> str:
        parts = [f"{p.max_samples} samples"]
        if p.time_limit_s:
            parts.append(f"{p.time_limit_s:g} s per frame")
        if p.crop_to_blanket:
            parts.append("border render around the blanket")
        return ", ".join(parts)

    return "Render profile: " + "; ".join(f"{n} ({about(p)})" for n, p in RENDER_PROFILES.items())


def _blanket_help() -> str:
    """The presets with their sizes, from :data:`BLANKET_PRESETS`."""
    sizes = "; ".join(
        f"{n} (drawn per video: size, upper edge, rotation, side offset, drop, fabric)"
        if b.draw == "varied"
        else f"{n} ({b.width_m:g} x {b.length_m:g} m)"
        for n, b in BLANKET_PRESETS.items()
    )
    return f"Blanket preset: {sizes}."


Profile = Annotated[ProfileName, typer.Option("--profile", help=_profile_help() + ".")]
Blanket = Annotated[BlanketName, typer.Option("--blanket", help=_blanket_help())]
Look = Annotated[
    LookName | None,
    typer.Option(
        "--look",
        help="What each video's seed draws: colour (the paper: the blanket's colour only)"
        " or varied (also a fabric pattern, plain, stripes, checks or heather, and the"
        " sun's direction and strength): the key look of the --config file's scene table.",
    ),
]
Frames = Annotated[
    int | None, typer.Option("--frames", min=1, help="At most N output frames per video.")
]
Grid = Annotated[
    int | None,
    typer.Option(
        "--grid", min=2, help="Cloth grid: rectangles per side of the blanket (paper: 75)."
    ),
]
Settle = Annotated[
    int | None,
    typer.Option("--settle", min=0, help="Settle frames before the video, at least (paper: 24)."),
]
SettleMax = Annotated[
    int | None,
    typer.Option(
        "--settle-max",
        min=0,
        help="Keep settling until the blanket is at rest, at most N frames (default 72).",
    ),
]
Scale = Annotated[
    float | None,
    typer.Option(
        "--scale", min=0.01, max=1.0, help="Render resolution: a fraction of the source frames."
    ),
]
Samples = Annotated[int | None, typer.Option("--samples", min=1, help="Max samples per pixel.")]
Window = Annotated[
    int | None, typer.Option("--window", min=1, help="Split valid stretches into N-frame windows.")
]
Split = Annotated[
    list[SplitChoice] | None, typer.Option("--split", help="Only this split (repeatable).")
]
Seq = Annotated[
    list[str] | None, typer.Option("--sequence", help="Only this sequence (repeatable).")
]
Variants = Annotated[
    int,
    typer.Option(
        "--variants",
        min=1,
        max=16,
        help="Videos rendered from each simulation, each with its own seed (colour; with"
        " --look varied also fabric and light); more than 1 splits the stages.",
    ),
]
SplitStages = Annotated[
    bool,
    typer.Option(
        "--split-stages/--combined",
        help="Simulate the cloth in one job (CPU workers, `farm worker --stages simulate`)"
        " and render in others (GPU, --stages render), or both in one job per video.",
    ),
]
Config = Annotated[
    Path | None,
    typer.Option(
        "--config",
        dir_okay=False,
        help="TOML file with the run's settings: tables scene, blanket, cloth and render"
        " (every key with its default: examples/run.toml). Options given on the command"
        " line override it: the profile and blanket presets replace its render and blanket"
        " tables, the other options one key each.",
    ),
]

# Where a run renders: ``farm run`` and ``farm demo`` start local workers with these,
# ``farm job`` renders with them itself (``farm worker`` has its own, in farm.worker.cli).
Device = Annotated[
    RenderDevice,
    typer.Option("--device", envvar="FARM_DEVICE", help="Render device."),
]
Gpu = Annotated[
    int | None,
    typer.Option("--gpu", min=0, help="GPU index for cuda/optix (default: every GPU of the type)."),
]
Threads = Annotated[
    int, typer.Option("--threads", min=0, help="CPU render threads (0: Cycles decides).")
]
Workers = Annotated[int, typer.Option("--workers", min=1, help="Local worker processes.")]

#: Where a value that does not count as given comes from (click's ParameterSource names;
#: Typer bundles its own click, so the enum is compared by name).
_DEFAULT_SOURCES = frozenset({"DEFAULT", "DEFAULT_MAP"})
#: The parameter through which Typer hands the wrapper the command's context.
_CTX = "_run_options_ctx"


@dataclass(frozen=True)
class RunOptions:
    """What a person chooses about a run on the command line (None: the preset's value).

    The field order is the order of the options in ``--help``. ``given`` is not an
    option: the names of the options the user passed (set by :func:`with_run_options`);
    None, for a RunOptions built in code, counts every value other than its default.
    """

    config: Config = None
    profile: Profile = DEFAULT_PROFILE
    blanket: Blanket = "paper"
    look: Look = None
    frames: Frames = None
    grid: Grid = None
    settle: Settle = None
    settle_max: SettleMax = None
    scale: Scale = None
    samples: Samples = None
    window: Window = None
    split: Split = None
    sequence: Seq = None
    variants: Variants = 1
    split_stages: SplitStages = False
    run: RunName = "main"
    given: frozenset[str] | None = field(default=None, metadata={"option": False})

    def is_given(self, name: str) -> bool:
        """Did the user choose this option (rather than leave its default)?"""
        if self.given is not None:
            return name in self.given
        return getattr(self, name) != _DEFAULTS[name]

    def run_settings(
        self,
        dataset_root: Path,
        smpl_dir: Path,
        output_root: Path | str,
        *,
        min_frames: int = 1,
    ) -> RunSettings:
        """The planner's input for these choices, over the ``--config`` file if any.
        Paths are made absolute, because workers elsewhere read them; an object-store
        URL is kept as it is."""
        config = load_run_config(self.config) if self.config is not None else None
        p_update: dict[str, object] = {}
        if self.scale is not None:
            p_update["resolution_scale"] = self.scale
        if self.samples is not None:
            p_update["max_samples"] = self.samples
        c_update: dict[str, object] = {}
        if self.grid is not None:
            c_update["grid"] = self.grid
        if self.settle is not None:
            c_update["settle_frames"] = self.settle
        if self.settle_max is not None:
            c_update["settle_max_frames"] = self.settle_max
        prof, scene = effective_settings(
            config,
            profile=self.profile,
            blanket=self.blanket,
            given={n for n in ("profile", "blanket") if self.is_given(n)},
            render=p_update,
            cloth=c_update,
            scene={"look": self.look} if self.look is not None else None,
        )
        for s in self.split or []:
            if s not in SPLITS:
                raise SettingsError(f"--split must be one of {', '.join(SPLITS)}, got {s!r}")
        out = normalize_location(output_root)
        for label, path in (("DATASET_ROOT", dataset_root), ("--smpl", smpl_dir)):
            if not path.is_dir():
                raise SettingsError(f"{label} {path} is not a directory")
        return RunSettings(
            name=self.run,
            dataset_root=dataset_root.resolve(),
            smpl_dir=smpl_dir.resolve(),
            output_root=out.resolve() if isinstance(out, Path) else out,
            splits=tuple(str(s) for s in self.split) if self.split else None,
            sequences=tuple(self.sequence) if self.sequence else None,
            window=self.window,
            frame_limit=self.frames,
            min_segment_frames=min_frames,
            profile=prof,
            scene=scene,
            variants=self.variants,
            split_stages=self.split_stages,
        )


_DEFAULTS = {f.name: f.default for f in fields(RunOptions)}
_HINTS = get_type_hints(RunOptions, include_extras=True)
#: RunOptions field -> its option type, in ``--help`` order: every option as declared.
RUN_OPTIONS: Mapping[str, Any] = {
    f.name: _HINTS[f.name] for f in fields(RunOptions) if f.metadata.get("option", True)
}

# -- ``farm job``'s options -------------------------------------------------------------
# The job renders one video, so it has no run name, window or split/sequence filters
# (its --split and --sequence pick the one video) and no variants or stage split (its
# --stage and --variant pick one stage); every setting of the video is the run's.

#: The fields ``farm job`` offers; the others keep their defaults.
JOB_OPTIONS: Mapping[str, Any] = {
    name: RUN_OPTIONS[name]
    for name in (
        "config",
        "frames",
        "profile",
        "blanket",
        "look",
        "grid",
        "settle",
        "settle_max",
        "scale",
        "samples",
    )
}

R = TypeVar("R")


def with_run_options(
    options: Mapping[str, Any] = RUN_OPTIONS,
) -> Callable[[Callable[..., R]], Callable[..., R]]:
    """Give a command the run options as one ``opts: RunOptions`` parameter.

    Typer only knows flat parameters, so the decorator shows it the command's signature
    with ``opts`` replaced by one parameter per entry of ``options`` (a RunOptions field
    and its option type), in place, and packs those values into a RunOptions before
    calling the command. Where ``opts`` stands in the signature is where the options
    appear in ``--help``. The options whose value click did not take from its default
    (the command line, an environment variable) are the RunOptions' ``given``: the
    wrapper asks Typer for the context (a ``typer.Context`` parameter: the command's
    own if it has one) to read each option's parameter source.
    """
    defaults = {name: _DEFAULTS[name] for name in RUN_OPTIONS}
    unknown = set(options) - set(defaults)
    if unknown:
        raise TypeError(f"not RunOptions fields: {', '.join(sorted(unknown))}")

    def decorate(command: Callable[..., R]) -> Callable[..., R]:
        sig = inspect.signature(command, eval_str=True)
        if "opts" not in sig.parameters:
            raise TypeError(f"{command.__name__} has no 'opts: RunOptions' parameter")
        kind = sig.parameters["opts"].kind
        own_ctx = next(
            (
                p.name
                for p in sig.parameters.values()
                if isinstance(p.annotation, type) and issubclass(p.annotation, typer.Context)
            ),
            None,
        )
        params: list[inspect.Parameter] = []
        for p in sig.parameters.values():
            if p.name != "opts":
                params.append(p)
                continue
            params += [
                inspect.Parameter(name, kind, default=defaults[name], annotation=annotation)
                for name, annotation in options.items()
            ]
        if own_ctx is None:  # ours, keyword-only, before a **kwargs if there is one
            at = next((i for i, p in enumerate(params) if p.kind is p.VAR_KEYWORD), len(params))
            params.insert(
                at,
                inspect.Parameter(_CTX, inspect.Parameter.KEYWORD_ONLY, annotation=typer.Context),
            )

        @functools.wraps(command)
        def wrapper(*args: Any, **kwargs: Any) -> R:
            ctx = kwargs.pop(_CTX, None) if own_ctx is None else kwargs.get(own_ctx)
            given = None
            if ctx is not None:
                given = frozenset(
                    name
                    for name in options
                    if (source := ctx.get_parameter_source(name)) is not None
                    and source.name not in _DEFAULT_SOURCES
                )
            values = {name: kwargs.pop(name) for name in options}
            opts = RunOptions(given=given, **values)
            return command(*args, opts=opts, **kwargs)

        # Typer reads both: the signature for the option types, the annotations for the
        # plain types. Both hold resolved objects, not the strings ``from __future__``
        # leaves in the command's own annotations.
        wrapper.__signature__ = sig.replace(parameters=params)  # type: ignore[attr-defined]
        hints = {p.name: p.annotation for p in params if p.annotation is not p.empty}
        if sig.return_annotation is not sig.empty:
            hints["return"] = sig.return_annotation
        wrapper.__annotations__ = hints
        return wrapper

    return decorate


__all__ = [
    "Blanket",
    "Config",
    "Device",
    "Gpu",
    "JOB_OPTIONS",
    "Look",
    "LookName",
    "Profile",
    "RUN_OPTIONS",
    "RunName",
    "RunOptions",
    "Smpl",
    "SplitName",
    "Threads",
    "Workers",
    "with_run_options",
]
