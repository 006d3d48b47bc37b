"""``farm job``: one job on this machine, promoted into the output layout.

The same path a farm worker takes (``farm.worker.execute.execute_job`` then
``farm.storage.layout.promote``), without Redis or Celery, with a progress bar.
``--stage simulate`` runs the cloth only and writes its track; ``--stage render``
renders a video from that track (``--variant K``: the K-th render of the simulation,
with its own seed and video name), without running the cloth solver.
"""

from __future__ import annotations

import secrets
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Literal

import typer
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from farm.cli.app import app
from farm.cli.console import stdout_console
from farm.cli.exit_codes import ExitCode, exit_code_for
from farm.cli.run_options import (
    JOB_OPTIONS,
    Device,
    Gpu,
    RunOptions,
    Smpl,
    with_run_options,
)
from farm.contract import (
    SPLITS,
    DeviceSettings,
    FailureClass,
    JobResult,
    JobSpec,
    JobStage,
    RenderDevice,
)
from farm.errors import FarmError
from farm.scheduler.inputs import check_job_inputs
from farm.scheduler.plan import SIM_SUFFIX, make_job
from farm.storage.layout import promote, staging_dir
from farm.storage.paths import cloth_track_path, job_work_dir, video_location
from farm.storage.roots import LocalRoot
from farm.storage.run_roots import record_run_roots
from farm.worker.blender_call import BlenderCall
from farm.worker.execute import execute_job

#: The run name of a one-off job: JobSpec's default, so seeds are ``derive_seed("local",
#: ...)`` as they always were for ``farm job``.
JOB_RUN = "local"
#: The job's segment is its whole sequence, whose length ``farm job`` does not read
#: (Blender stops at its end): equal segment end and sequence length tell ``make_job``
#: that only ``--frames`` limits the video.
WHOLE_SEQUENCE = 2**31 - 1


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


def job_exit_code(result: JobResult) -> ExitCode:
    """``farm job``'s exit status for its result: OK only when a video was made.

    USAGE (2) for bad input (fix the data, do not retry); FAILED (1) for any other
    failure class, also one whose stop reason is not an error (a blanket that blew up
    while settling ends as ``simulation_unstable`` with class ``simulation``), and for a
    job that wrote no frame (a video of nothing, e.g. an invalid camera pose at its
    start frame): a script that runs ``farm job`` must not take either for a finished
    video.
    """
    if result.failure_class is FailureClass.BAD_INPUT:
        return ExitCode.USAGE
    if result.failure_class is not None or not result.ok or not result.frames_written:
        return ExitCode.FAILED
    return ExitCode.OK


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


#: ``--split`` of ``farm job``: a split, or ``auto`` (the one whose folder holds the
#: sequence).
JobSplit = Literal[(*SPLITS, "auto")]  # type: ignore[valid-type]


def _staged(
    spec: JobSpec, out: Path, stage: JobStage, track: Path | None, variant: int, token: str
) -> JobSpec:
    """The job's spec for ``stage``: its cloth track, a variant's seed, and a work folder
    named after what it makes (``<video>.sim.<token>`` for a simulation)."""
    if stage is JobStage.SIMULATE and variant:
        raise typer.BadParameter("a simulation has no variant (it feeds them all)", "--variant")
    if stage is JobStage.ALL and (track is not None or variant):
        raise typer.BadParameter("--track and --variant need --stage simulate or render", "--stage")
    if stage is JobStage.ALL:
        return spec
    where = (
        track.resolve() if track else cloth_track_path(out, spec.run, spec.split, spec.track_name)
    )
    staged = spec.for_stage(stage, where, variant)
    name = staged.track_name + SIM_SUFFIX if stage is JobStage.SIMULATE else staged.video_name
    return staged.model_copy(update={"output_dir": job_work_dir(out, name, token)})


@app.command("job")
@with_run_options(JOB_OPTIONS)
def job(
    dataset_root: Annotated[Path, typer.Argument(help="3DPW root (sequenceFiles/, imageFiles/).")],
    smpl: Smpl,
    sequence: Annotated[
        str, typer.Option("--sequence", help="Sequence name, e.g. downtown_walking_00.")
    ],
    out: Annotated[
        Path, typer.Option("--out", help="Output root for the video (the farm's output layout).")
    ],
    subject: Annotated[
        int, typer.Option("--subject", min=0, max=9, help="Subject (person) of the sequence.")
    ] = 0,
    start: Annotated[
        int, typer.Option("--start", min=0, help="Source frame the video starts at.")
    ] = 0,
    split: Annotated[
        JobSplit,
        typer.Option("--split", help="The sequence's split (auto: the one that holds it)."),
    ] = "auto",
    *,
    opts: RunOptions,
    device: Device = RenderDevice.CPU,
    gpu: Gpu = None,
    seed: Annotated[
        int | None, typer.Option("--seed", min=0, help="Seed (default: from the job).")
    ] = None,
    timeout: Annotated[
        float | None, typer.Option("--timeout", help="Kill the job after this many seconds.")
    ] = None,
    stage: Annotated[
        JobStage,
        typer.Option(
            "--stage",
            help="all: simulate and render; simulate: the cloth only, written to --track;"
            " render: the video from --track, no cloth solver.",
        ),
    ] = JobStage.ALL,
    track: Annotated[
        Path | None,
        typer.Option(
            "--track",
            dir_okay=False,
            help="The cloth track a simulate job writes and a render job reads"
            " (default: OUT/.farm/tracks/local/SPLIT/VIDEO.npz).",
        ),
    ] = None,
    variant: Annotated[
        int,
        typer.Option(
            "--variant",
            min=0,
            max=99,
            help="Which render of the simulation: its own seed (colour) and video name"
            " (_v<K>); 0 is the simulation's own seed.",
        ),
    ] = 0,
) -> None:
    """Render one augmented video locally and promote it into OUT (or one of its stages)."""
    console = stdout_console()
    dataset_root = dataset_root.resolve()
    out = out.resolve()
    try:
        if gpu is not None and device is RenderDevice.CPU:
            raise typer.BadParameter("--gpu needs --device cuda or optix", param_hint="--gpu")
        if split == "auto":
            split = find_split(dataset_root, sequence)
        run = replace(opts, run=JOB_RUN).run_settings(dataset_root, smpl, out)
        # What the job reads, before Blender starts (seconds) on input it cannot use.
        check_job_inputs(run.dataset_root, run.smpl_dir, split, sequence, subject, start)
        token = secrets.token_hex(4)
        planned = make_job(
            run,
            split,
            sequence,
            subject,
            start,
            WHOLE_SEQUENCE,
            WHOLE_SEQUENCE,
            seed=seed,
            device=DeviceSettings(device=device, gpu_index=gpu),
            output_dir=job_work_dir(out, f"{sequence}_s{subject}_f{start:05d}", token),
        )
        spec = _staged(planned.spec, out, stage, track, variant, token)
        name = spec.video_name
        final = Path(video_location(out, split, sequence, name))
    except (FarmError, ValueError, typer.BadParameter) as exc:
        console.print(f"[red]error:[/red] {escape(str(exc))}", highlight=False, soft_wrap=True)
        raise typer.Exit(exit_code_for(exc)) from exc
    if final.exists():  # the output root's state forbids it: a conflict, not bad input
        console.print(f"[red]error:[/red] {final} already exists; remove it to render again")
        raise typer.Exit(ExitCode.CONFLICT)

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

        call = BlenderCall(on_progress=on_progress, timeout_s=timeout, log_path=log_path)
        result = execute_job(spec, staging, call)
    promoted = None
    if spec.stage is JobStage.SIMULATE:
        if result.ok:
            console.print(f"cloth track: {spec.cloth_track} ({len(result.frames_written)} frames)")
    elif result.ok and result.frames_written:  # a video of no frames is not promoted
        record_run_roots(LocalRoot(out), spec)  # what its manifest is relative to
        if promote(staging, final):
            promoted = final
        else:
            console.print(f"[yellow]{final} appeared meanwhile; kept {staging}[/yellow]")
    console.print(_result_table(result, promoted))
    console.print(f"job folder (renders, log): {spec.output_dir}")
    code = job_exit_code(result)
    if code is ExitCode.OK:
        return
    if not result.ok:
        console.print(f"[red]job failed ({result.failure_class}):[/red] {result.message}")
    elif not result.frames_written:
        console.print(
            f"[red]no video: no frame written ({result.stop_reason.value}):[/red] {result.message}"
        )
    else:
        console.print(
            f"[red]job stopped with failure class {result.failure_class}"
            f" ({result.stop_reason.value}):[/red] {result.message}"
        )
    raise typer.Exit(code)
