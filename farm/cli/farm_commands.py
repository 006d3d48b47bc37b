"""``farm run``, ``farm submit``, ``farm worker`` and ``farm demo``.

``run`` is the whole farm on this machine (embedded Redis, local workers); ``submit``
plans a run onto a cluster's Redis, where ``worker`` processes anywhere pick it up;
``demo`` makes the bundled sample and runs it through the local farm.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from farm.cli.app import app
from farm.cli.console import stderr_console, stdout_console
from farm.cli.exit_codes import ExitCode
from farm.cli.operator_common import fail
from farm.cli.options import ByOpt, RequiredRedisOpt
from farm.cli.run_options import (
    Device,
    Gpu,
    RunOptions,
    Smpl,
    Threads,
    Workers,
    with_run_options,
)
from farm.contract import RenderDevice
from farm.errors import FarmError
from farm.scheduler.plan import RunSettings
from farm.scheduler.priority import RunPriority
from farm.settings import FarmSettings
from farm.storage.roots import open_root
from farm.worker.cli import worker_main

console = stdout_console()
#: Where ``farm run``'s progress bar draws (on a terminal; off one, lines on ``console``).
err_console = stderr_console()


def build_run_settings(
    *,
    name: str,
    dataset_root: Path,
    smpl_dir: Path,
    output_root: Path | str,
    min_frames: int = 1,
    splits: list[str] | None = None,
    sequences: list[str] | None = None,
    **choices: Any,
) -> RunSettings:
    """Run settings from loose keywords (``config``, ``profile``, ``blanket``, ``frames``,
    ... as in :class:`RunOptions`), for callers that are not a command: the demo, tests.
    Over a ``config`` file, a keyword counts as given when it is not the default."""
    opts = RunOptions(run=name, split=splits, sequence=sequences, **choices)
    return opts.run_settings(dataset_root, smpl_dir, output_root, min_frames=min_frames)


def _fail(exc: Exception) -> typer.Exit:
    """One line on stderr, as every command's errors (:func:`operator_common.fail`)."""
    return fail(exc)


def _run_exit(interrupted: bool, ok: bool) -> None:
    """The end of ``farm run`` / ``farm demo``: INTERRUPTED after Ctrl-C, FAILED when a
    job failed."""
    if interrupted:
        raise typer.Exit(ExitCode.INTERRUPTED)
    if not ok:
        raise typer.Exit(ExitCode.FAILED)


# The output roots of `run` and `submit` (the other shared options: run_options).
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
    str,
    typer.Option(
        "--out",
        help="Output root for the videos and the run's own Redis (a path; the operator"
        " commands find the run with --farm-out this folder).",
    ),
]


@app.command("run")
@with_run_options()
def run_command(
    dataset_root: Annotated[Path, typer.Argument(help="3DPW root (sequenceFiles/, imageFiles/).")],
    smpl: Smpl,
    out: LocalOut,
    workers: Workers = 1,
    *,
    opts: RunOptions,
    device: Device = RenderDevice.CPU,
    gpu: Gpu = None,
    threads: Threads = 0,
) -> None:
    """Run the whole farm on this machine (embedded Redis, local workers) until done.

    Progress: a bar with the jobs done and an ETA on a terminal (stderr), a line per
    change otherwise."""
    from farm.cli.progress import run_progress
    from farm.local.run import print_report, run_local

    try:
        settings = opts.run_settings(dataset_root, smpl, out)
        with run_progress(err_console, console) as progress:
            report = run_local(
                settings,
                workers=workers,
                device=device,
                gpu=gpu,
                threads=threads,
                console=console,
                progress=progress,
            )
    except (FarmError, ValueError) as exc:
        raise _fail(exc) from None
    print_report(report, console)
    _run_exit(report.interrupted, report.ok)


@app.command("submit")
@with_run_options()
def submit_command(
    dataset_root: Annotated[Path, typer.Argument(help="3DPW root, as the workers see it.")],
    smpl: Smpl,
    out: Out,
    redis_url: RequiredRedisOpt,
    priority: Annotated[
        RunPriority | None,
        typer.Option(
            "--priority",
            case_sensitive=False,
            help="How soon its jobs start next to other runs' (urgent, high, normal, low;"
            " a new run is normal). `farm priority` changes it later.",
        ),
    ] = None,
    by: ByOpt = None,
    take_over: Annotated[
        bool,
        typer.Option(
            "--take-over-output-root",
            help="Use an output root marked by another ledger, one gone for good (wiped,"
            " restarted empty): its videos are kept and complete their jobs.",
        ),
    ] = False,
    *,
    opts: RunOptions,
) -> None:
    """Plan a run and queue its jobs on a cluster's Redis (idempotent)."""
    from farm.operator.actions import default_operator
    from farm.scheduler.connection import connect
    from farm.scheduler.maintenance import Maintenance
    from farm.scheduler.plan import plan_run
    from farm.scheduler.submit import submit_run
    from farm.storage.ledger_mark import claim_output_root

    try:
        settings = FarmSettings()
        rs = opts.run_settings(dataset_root, smpl, out)
        root = open_root(rs.output_root, settings)
        root.check()
        plan = plan_run(rs)  # its inputs checked before the ledger hears of it
        with connect(redis_url, settings=settings) as conn:
            claim_output_root(
                root, conn.ledger.ledger_id(), conn.target.display, take_over=take_over
            )
            result = submit_run(
                conn.ledger,
                rs,
                conn.publisher,
                plan=plan,
                priority=priority,
                by=by or default_operator(),
                output=root,
            )
            Maintenance(conn.ledger, conn.publisher, settings).reconcile(force=True)
    except (FarmError, ValueError) as exc:
        raise _fail(exc) from None
    if result.relocated:
        console.print(f"run {rs.name}: {result.relocated}", highlight=False, soft_wrap=True)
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


@app.command("demo")
def demo_command(
    out: Annotated[
        Path, typer.Option("--out", help="Where the sample, farm output and export go.")
    ] = Path("demo-out"),
    workers: Workers = 2,
) -> None:
    """Make the bundled sample and run it through the local farm."""
    from farm.cli.progress import run_progress
    from farm.local.run import print_report, run_local
    from farm.sample import write_sample

    out = out.resolve()
    console.print(f"demo: writing the sample data to {out / 'sample'}")
    try:
        sample = write_sample(out / "sample", n_frames=DEMO_SAMPLE_FRAMES)
        rs = RunOptions(run="demo", **DEMO).run_settings(  # type: ignore[arg-type]
            sample.dataset_root, sample.smpl_dir, out / "farm"
        )
        console.print(
            "demo: fast profile, {samples} samples, resolution x{scale}, blanket grid {grid},"
            " {settle} settle frames, at most {frames} frames per video,"
            " {workers} local workers".format(**DEMO, workers=workers)
        )
        with run_progress(err_console, console) as progress:
            report = run_local(rs, workers=workers, console=console, progress=progress)
    except (FarmError, ValueError) as exc:
        raise _fail(exc) from None
    print_report(report, console)
    from farm.export import export_demo

    export = export_demo(out / "farm", out / "export", console=console)
    console.print(f"frames: {out / 'farm'}/<split>/<sequence>/<video>/image_XXXXX.jpg")
    console.print(f"export: {export}")
    _run_exit(report.interrupted, report.ok)
