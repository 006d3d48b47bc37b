"""``farm job``: one job on this machine, promoted into the output layout.

The same path a farm worker takes (``farm.worker.execute.execute_job`` then
``farm.storage.layout.promote``), without Redis or Celery, with a progress bar.
"""

from __future__ import annotations

import secrets
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from farm.cli import app
from farm.contract import (
    RENDER_PROFILES,
    SPLITS,
    ClothSettings,
    DeviceSettings,
    JobResult,
    JobSpec,
    RenderDevice,
    RenderProfile,
    SceneSettings,
    derive_seed,
    video_name,
)
from farm.storage.layout import promote, staging_dir, video_dir
from farm.worker.execute import execute_job

WORK = ".work"


def find_split(dataset_root: Path, sequence: str) -> str:
    """The split whose ``sequenceFiles/<split>/`` folder holds ``<sequence>.pkl``."""
    found = [
        s for s in SPLITS if (dataset_root / "sequenceFiles" / s / f"{sequence}.pkl").is_file()
    ]
    if not found:
        raise typer.BadParameter(
            f"no sequenceFiles/{{{','.join(SPLITS)}}}/{sequence}.pkl under {dataset_root}",
            param_hint="--sequence",
        )
    if len(found) > 1:
        raise typer.BadParameter(
            f"{sequence}.pkl is in several splits ({', '.join(found)}): pass --split",
            param_hint="--split",
        )
    return found[0]


def _result_table(result: JobResult, final: Path | None) -> Table:
    t = Table(show_header=False, box=None)
    t.add_row("video", result.video)
    t.add_row("stop reason", result.stop_reason.value)
    if result.failure_class:
        t.add_row("failure class", result.failure_class.value)
    t.add_row("message", result.message.splitlines()[0] if result.message else "")
    fw = result.frames_written
    t.add_row("frames written", f"{len(fw)}" + (f" ({fw[0]}..{fw[-1]})" if fw else ""))
    t.add_row("stop frame", "-" if result.stop_frame is None else str(result.stop_frame))
    t.add_row("blanket colour (RGB)", ", ".join(f"{c:.3f}" for c in result.blanket_color))
    t.add_row("simulate / frame", f"{result.per_frame_simulate_s:.2f} s")
    t.add_row("render / frame", f"{result.per_frame_render_s:.2f} s")
    t.add_row("total", f"{result.timings.total_s:.1f} s")
    if final is not None:
        t.add_row("output", str(final))
    return t


@app.command("job")
def job(
    dataset_root: Annotated[Path, typer.Argument(help="3DPW root (sequenceFiles/, imageFiles/).")],
    smpl: Annotated[Path, typer.Option("--smpl", help="Folder with the SMPL model files.")],
    sequence: Annotated[str, typer.Option(help="Sequence name, e.g. downtown_walking_00.")],
    out: Annotated[Path, typer.Option(help="Output root (the farm's output layout).")],
    subject: Annotated[int, typer.Option(min=0, max=9)] = 0,
    start: Annotated[int, typer.Option(min=0, help="Source frame the video starts at.")] = 0,
    split: Annotated[str, typer.Option(help="train|validation|test, or auto.")] = "auto",
    frames: Annotated[int | None, typer.Option(min=1, help="Stop after N frames.")] = None,
    profile: Annotated[
        str, typer.Option(help=f"Render profile: {'|'.join(RENDER_PROFILES)}.")
    ] = "paper",
    preset: Annotated[str, typer.Option(help="Blanket preset: paper|full_body.")] = "paper",
    grid: Annotated[int | None, typer.Option(min=2, help="Cloth rectangles per side.")] = None,
    scale: Annotated[float | None, typer.Option(help="Render resolution scale (0, 1].")] = None,
    device: Annotated[RenderDevice, typer.Option(help="Render device.")] = RenderDevice.CPU,
    gpu: Annotated[int | None, typer.Option(min=0, help="GPU index (cuda/optix).")] = None,
    seed: Annotated[int | None, typer.Option(min=0, help="Seed (default: from the job).")] = None,
    timeout: Annotated[float | None, typer.Option(help="Kill the job after this many s.")] = None,
) -> None:
    """Render one augmented video locally and promote it into OUT."""
    console = Console()
    dataset_root = dataset_root.resolve()
    out = out.resolve()
    try:
        if gpu is not None and device is RenderDevice.CPU:
            raise typer.BadParameter("--gpu needs --device cuda or optix", param_hint="--gpu")
        if split == "auto":
            split = find_split(dataset_root, sequence)
        render = RenderProfile.named(profile)
        if scale is not None:
            render = RenderProfile.model_validate(
                {**render.model_dump(), "resolution_scale": scale}
            )
        scene = SceneSettings.preset(preset)
        if grid is not None:
            cloth = ClothSettings.model_validate({**scene.cloth.model_dump(), "grid": grid})
            scene = scene.model_copy(update={"cloth": cloth})
        token = secrets.token_hex(4)
        name = video_name(sequence, subject, start)
        spec = JobSpec(
            dataset_root=dataset_root,
            smpl_dir=smpl.resolve(),
            split=split,
            sequence=sequence,
            subject=subject,
            start_frame=start,
            frame_limit=frames,
            seed=derive_seed("local", split, sequence, subject, start) if seed is None else seed,
            profile=render,
            scene=scene,
            device=DeviceSettings(device=device, gpu_index=gpu),
            output_dir=out / WORK / f"{name}.{token}",
        )
        final = video_dir(out, split, sequence, name)
    except (ValueError, typer.BadParameter) as exc:
        console.print(f"[red]error:[/red] {exc}")
        raise typer.Exit(2) from exc
    if final.exists():
        console.print(f"[red]error:[/red] {final} already exists; remove it to render again")
        raise typer.Exit(1)

    staging = staging_dir(out, name, token)
    log_path = spec.output_dir / "job.log"
    spec.output_dir.mkdir(parents=True, exist_ok=True)
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
    ) as bar:
        task = bar.add_task("starting Blender", total=None, info="")

        def on_progress(event: dict) -> None:
            stage = event.get("stage")
            if stage == "prepared":
                bar.update(task, description="inputs ready", info=f"{event.get('frames')} frames")
            elif stage == "settle":
                bar.update(
                    task, description="settling", completed=event["done"], total=event["total"]
                )
            elif stage == "frame":
                bar.update(
                    task,
                    description="frames",
                    completed=event["done"],
                    total=event["total"],
                    info=f"frame {event['frame']}  d={event['min_distance_m']:.3f} m",
                )

        result = execute_job(
            spec, staging, on_progress=on_progress, timeout_s=timeout, log_path=log_path
        )
    promoted = None
    if result.ok:
        if promote(staging, final):
            promoted = final
        else:
            console.print(f"[yellow]{final} appeared meanwhile; kept {staging}[/yellow]")
    console.print(_result_table(result, promoted))
    console.print(f"job folder (renders, log): {spec.output_dir}")
    if not result.ok:
        console.print(f"[red]job failed ({result.failure_class}):[/red] {result.message}")
        raise typer.Exit(2 if result.failure_class == "bad_input" else 1)
