"""``farm run``, ``farm submit``, ``farm worker`` and ``farm demo``.

``run`` is the whole farm on this machine (embedded Redis, local workers); ``submit``
plans a run onto a cluster's Redis, where ``worker`` processes anywhere pick it up;
``demo`` makes the bundled sample and runs it through the local farm.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from farm.cli import app
from farm.contract import SPLITS, RenderProfile, SceneSettings
from farm.errors import FarmError, SettingsError
from farm.scheduler.plan import RunSettings
from farm.settings import FarmSettings
from farm.storage.roots import OutputRoot, normalize_location
from farm.worker.cli import worker_main

console = Console()

from farm.worker.cli import Device  # noqa: E402


def build_run_settings(
    *,
    name: str,
    dataset_root: Path,
    smpl_dir: Path,
    output_root: Path | str,
    profile: str = "paper",
    blanket: str = "paper",
    frames: int | None = None,
    grid: int | None = None,
    settle: int | None = None,
    settle_max: int | None = None,
    scale: float | None = None,
    samples: int | None = None,
    window: int | None = None,
    min_frames: int = 1,
    splits: list[str] | None = None,
    sequences: list[str] | None = None,
) -> RunSettings:
    """Run settings from command-line choices (paths made absolute: workers elsewhere
    read them; an object-store URL is kept as it is)."""
    try:
        prof = RenderProfile.named(profile)
        scene = SceneSettings.preset(blanket)
    except ValueError as exc:
        raise SettingsError(str(exc)) from None
    p_update: dict[str, object] = {}
    if scale is not None:
        p_update["resolution_scale"] = scale
    if samples is not None:
        p_update["max_samples"] = samples
    if p_update:
        prof = RenderProfile.model_validate({**prof.model_dump(), **p_update})
    c_update: dict[str, object] = {}
    if grid is not None:
        c_update["grid"] = grid
    if settle is not None:
        c_update["settle_frames"] = settle
    if settle_max is not None:
        c_update["settle_max_frames"] = settle_max
    if c_update:
        cloth = scene.cloth.model_validate({**scene.cloth.model_dump(), **c_update})
        scene = scene.model_copy(update={"cloth": cloth})
    for s in splits or []:
        if s not in SPLITS:
            raise SettingsError(f"--split must be one of {', '.join(SPLITS)}, got {s!r}")
    out = normalize_location(output_root)
    for label, path in (("DATASET_ROOT", dataset_root), ("--smpl", smpl_dir)):
        if not path.is_dir():
            raise SettingsError(f"{label} {path} is not a directory")
    return RunSettings(
        name=name,
        dataset_root=dataset_root.resolve(),
        smpl_dir=smpl_dir.resolve(),
        output_root=out.resolve() if isinstance(out, Path) else out,
        splits=tuple(splits) if splits else None,
        sequences=tuple(sequences) if sequences else None,
        window=window,
        frame_limit=frames,
        min_segment_frames=min_frames,
        profile=prof,
        scene=scene,
    )


def _fail(exc: Exception) -> typer.Exit:
    console.print(f"[red]error:[/red] {exc}")
    return typer.Exit(2)


# Options shared by `run` and `submit`.
RunName = Annotated[str, typer.Option("--run", help="Run name (ids, seeds and ledger keys).")]
Smpl = Annotated[Path, typer.Option("--smpl", help="Folder with the SMPL model files.")]
Out = Annotated[
    str,
    typer.Option(
        "--out",
        envvar="FARM_OUTPUT_ROOT",
        help="Output root for the videos: a path, or s3://bucket/prefix (endpoint and"
        " credentials: FARM_S3_* or AWS_* settings).",
    ),
]
LocalOut = Annotated[
    str, typer.Option("--out", help="Output root for the videos and the run's own Redis (a path).")
]
Profile = Annotated[str, typer.Option("--profile", help="Render profile: paper or fast.")]
Blanket = Annotated[str, typer.Option("--blanket", help="Blanket preset: paper or full_body.")]
Frames = Annotated[
    int | None, typer.Option("--frames", min=1, help="At most N output frames per video.")
]
Grid = Annotated[int | None, typer.Option("--grid", min=2, help="Blanket grid (paper: 75).")]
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
    float | None, typer.Option("--scale", min=0.01, max=1.0, help="Render resolution scale.")
]
Samples = Annotated[int | None, typer.Option("--samples", min=1, help="Max samples per pixel.")]
Window = Annotated[
    int | None, typer.Option("--window", min=1, help="Split valid stretches into N-frame windows.")
]
Split = Annotated[list[str] | None, typer.Option("--split", help="Only this split (repeatable).")]
Seq = Annotated[
    list[str] | None, typer.Option("--sequence", help="Only this sequence (repeatable).")
]


@app.command("run")
def run_command(
    dataset_root: Annotated[Path, typer.Argument(help="3DPW root (sequenceFiles/, imageFiles/).")],
    smpl: Smpl,
    out: LocalOut,
    workers: Annotated[int, typer.Option("--workers", min=1, help="Local worker processes.")] = 1,
    profile: Profile = "paper",
    blanket: Blanket = "paper",
    frames: Frames = None,
    grid: Grid = None,
    settle: Settle = None,
    settle_max: SettleMax = None,
    scale: Scale = None,
    samples: Samples = None,
    window: Window = None,
    split: Split = None,
    sequence: Seq = None,
    run: RunName = "main",
    device: Device = "cpu",
    gpu: Annotated[int | None, typer.Option("--gpu", min=0, help="GPU index.")] = None,
    threads: Annotated[int, typer.Option("--threads", min=0, help="CPU render threads.")] = 0,
) -> None:
    """Run the whole farm on this machine (embedded Redis, local workers) until done."""
    from farm.local.run import print_report, run_local

    try:
        settings = build_run_settings(
            name=run,
            dataset_root=dataset_root,
            smpl_dir=smpl,
            output_root=out,
            profile=profile,
            blanket=blanket,
            frames=frames,
            grid=grid,
            settle=settle,
            settle_max=settle_max,
            scale=scale,
            samples=samples,
            window=window,
            splits=split,
            sequences=sequence,
        )
        report = run_local(
            settings, workers=workers, device=device, gpu=gpu, threads=threads, console=console
        )
    except (FarmError, ValueError) as exc:
        raise _fail(exc) from None
    print_report(report, console)
    if report.interrupted:
        raise typer.Exit(130)
    if not report.ok:
        raise typer.Exit(1)


@app.command("submit")
def submit_command(
    dataset_root: Annotated[Path, typer.Argument(help="3DPW root, as the workers see it.")],
    smpl: Smpl,
    out: Out,
    redis_url: Annotated[
        str,
        typer.Option(
            "--redis",
            envvar="FARM_REDIS_URL",
            help="Redis URL: redis://:PASSWORD@HOST:PORT/DB, rediss:// for TLS.",
        ),
    ],
    profile: Profile = "paper",
    blanket: Blanket = "paper",
    frames: Frames = None,
    grid: Grid = None,
    settle: Settle = None,
    settle_max: SettleMax = None,
    scale: Scale = None,
    samples: Samples = None,
    window: Window = None,
    split: Split = None,
    sequence: Seq = None,
    run: RunName = "main",
) -> None:
    """Plan a run and queue its jobs on a cluster's Redis (idempotent)."""
    from farm.broker.celery_app import make_celery, publish_jobs
    from farm.broker.connection import parse_redis_url
    from farm.scheduler.ledger import Ledger
    from farm.scheduler.maintenance import Maintenance
    from farm.scheduler.submit import submit_run
    from farm.worker.runner import check_redis

    try:
        settings = FarmSettings()
        rs = build_run_settings(
            name=run,
            dataset_root=dataset_root,
            smpl_dir=smpl,
            output_root=out,
            profile=profile,
            blanket=blanket,
            frames=frames,
            grid=grid,
            settle=settle,
            settle_max=settle_max,
            scale=scale,
            samples=samples,
            window=window,
            splits=split,
            sequences=sequence,
        )
        OutputRoot.open(rs.output_root, settings).check()
        client = check_redis(redis_url)
        ledger = Ledger(client, settings)
        celery = make_celery(parse_redis_url(redis_url), settings)

        def publish(ids: list[str]) -> None:
            publish_jobs(celery, ids, settings.queue)

        result = submit_run(ledger, rs, publish)
        Maintenance(ledger, publish, settings).reconcile(force=True)
    except (FarmError, ValueError) as exc:
        raise _fail(exc) from None
    for s, q, why in result.bad_sequences:
        console.print(f"[yellow]unreadable sequence {s}/{q}: its job will fail:[/yellow] {why}")
    console.print(
        f"run {rs.name}: {result.planned} jobs over {result.tracks} subject tracks in"
        f" {result.sequences} sequences; {len(result.added)} new jobs queued"
        + ("" if result.new_run else " (the run already existed)")
    )


# ``farm worker`` lives in farm.worker.cli, so that ``python -m farm.worker`` (what
# local mode starts) runs the same command without importing every CLI module.
app.command("worker")(worker_main)


#: The demo's settings: a few minutes on two CPU cores. The sample's sequences have
#: 96 frames, so with at most 24 frames per video every subject gets a follow-up video
#: 48 frames after its first (the paper's restart rule) where its stretch allows. The
#: blanket settles as in a real run (24 frames, then until at rest), so the first
#: frame shows it lying on the body, not still falling.
DEMO = {
    "profile": "fast",
    "grid": 24,
    "settle": 24,
    "scale": 0.5,
    "samples": 16,
    "frames": 24,
}
DEMO_SAMPLE_FRAMES = 96


def export_hook(out: Path, farm_out: Path, console: Console) -> Path | None:
    """The demo's last step: export the farm's videos (the export stage, when present)."""
    try:
        from farm.export import export_demo  # type: ignore[attr-defined]
    except ImportError:
        console.print("export: not part of this build yet; the demo ends after the farm run")
        return None
    return export_demo(farm_out, out / "export", console=console)


@app.command("demo")
def demo_command(
    out: Annotated[
        Path, typer.Option("--out", help="Where the sample, farm output and export go.")
    ] = Path("demo-out"),
    workers: Annotated[int, typer.Option("--workers", min=1, help="Local worker processes.")] = 2,
) -> None:
    """Make the bundled sample and run it through the local farm."""
    from farm.local.run import print_report, run_local
    from farm.sample import write_sample

    out = out.resolve()
    console.print(f"demo: writing the sample data to {out / 'sample'}")
    try:
        sample = write_sample(out / "sample", n_frames=DEMO_SAMPLE_FRAMES)
        rs = build_run_settings(
            name="demo",
            dataset_root=sample.dataset_root,
            smpl_dir=sample.smpl_dir,
            output_root=out / "farm",
            **DEMO,  # type: ignore[arg-type]
        )
        console.print(
            "demo: fast profile, {samples} samples, resolution x{scale}, blanket grid {grid},"
            " {settle} settle frames, at most {frames} frames per video,"
            " {workers} local workers".format(**DEMO, workers=workers)
        )
        report = run_local(rs, workers=workers, console=console)
    except (FarmError, ValueError) as exc:
        raise _fail(exc) from None
    print_report(report, console)
    export = export_hook(out, out / "farm", console)
    console.print(f"frames: {out / 'farm'}/<split>/<sequence>/<video>/image_XXXXX.jpg")
    if export is not None:
        console.print(f"export: {export}")
    if report.interrupted:
        raise typer.Exit(130)
    if not report.ok:
        raise typer.Exit(1)
