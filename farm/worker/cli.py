"""``farm worker`` (also ``python -m farm.worker``): one render worker.

Kept apart from :mod:`farm.cli` so that starting a worker imports only what a worker
needs (no torch, no dashboard): local mode starts its workers as
``python -m farm.worker``, which is this same command.
"""

from __future__ import annotations

import logging
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape

from farm.errors import FarmError, SettingsError
from farm.settings import FarmSettings, WorkerSettings


class Stages(StrEnum):
    """Which queues a worker consumes (see :func:`farm.broker.queues.worker_queues`)."""

    ALL = "all"
    SIMULATE = "simulate"
    RENDER = "render"


class LogLevel(StrEnum):
    """The log levels a worker takes (Python's, as Celery's ``--loglevel`` names them)."""

    DEBUG = "DEBUG"
    INFO = "INFO"
    WARNING = "WARNING"
    ERROR = "ERROR"


Device = Annotated[
    str, typer.Option("--device", help="Render device: cpu, cuda or optix.", envvar="FARM_DEVICE")
]


def worker_main(
    redis_url: Annotated[
        str,
        typer.Option(
            "--redis",
            envvar="FARM_REDIS_URL",
            help="Redis URL: redis://:PASSWORD@HOST:PORT/DB, rediss:// for TLS.",
        ),
    ],
    device: Device = "cpu",
    gpu: Annotated[
        int | None, typer.Option("--gpu", min=0, help="GPU index (default: all of the type).")
    ] = None,
    concurrency: Annotated[
        int, typer.Option("--concurrency", min=1, help="Jobs at once (one per GPU is best).")
    ] = 1,
    name: Annotated[str | None, typer.Option("--name", help="Worker name in the ledger.")] = None,
    threads: Annotated[
        int,
        typer.Option(
            "--threads",
            min=0,
            help="CPU threads of each Blender process: Cycles, the cloth solver (TBB) and"
            " the BLAS/torch pools (0: all the process may use).",
        ),
    ] = 0,
    work_dir: Annotated[
        Path | None, typer.Option("--work-dir", help="Node-local scratch for Blender's work dirs.")
    ] = None,
    stages: Annotated[
        Stages,
        typer.Option(
            "--stages",
            envvar="FARM_WORKER_STAGES",
            help="Which jobs it takes: simulate (cloth, CPU), render (Cycles, GPU), or all"
            " (both stages and combined jobs).",
        ),
    ] = Stages.ALL,
    blender_session: Annotated[
        bool,
        typer.Option(
            "--blender-session/--no-blender-session",
            envvar="FARM_BLENDER_SESSION",
            help="Render-stage jobs run one after another in one long-lived Blender per"
            " slot (a factory-empty scene each, a fresh process every 50 jobs) instead of"
            " a Blender process each: saves Python's and Blender's start per job."
            " Simulations and combined jobs always get a process each.",
        ),
    ] = False,
    loglevel: Annotated[
        LogLevel,
        typer.Option(
            "--loglevel", case_sensitive=False, help="How much the worker and Celery log."
        ),
    ] = LogLevel.INFO,
) -> None:
    """A Celery worker that renders jobs from the ledger, one at a time."""
    from farm.worker.runner import default_worker_name, run_worker

    logging.basicConfig(
        level=loglevel.value, format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    console = Console(stderr=True)
    try:
        if device not in ("cpu", "cuda", "optix"):
            raise SettingsError(f"--device must be cpu, cuda or optix, got {device!r}")
        ws = WorkerSettings(
            name=name or default_worker_name(device, gpu),
            device=device,
            gpu=gpu,
            threads=threads,
            work_root=str(work_dir.resolve()) if work_dir else None,
            stages=stages.value,
            blender_session=blender_session,
        )
        rc = run_worker(
            redis_url,
            worker=ws,
            settings=FarmSettings(),
            concurrency=concurrency,
            loglevel=loglevel.value,
        )
    except (FarmError, ValueError) as exc:
        console.print(f"[red]error:[/red] {escape(str(exc))}", highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None
    raise typer.Exit(rc)
