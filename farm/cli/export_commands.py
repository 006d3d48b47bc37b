"""``farm export`` (BlanketGen-3DPW for HybrIK) and ``farm eval`` (PA-MPJPE table, or
the 2D keypoint scores)."""

from __future__ import annotations

import contextlib
import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Literal

import typer
from rich.markup import escape

from farm.cli.app import app
from farm.cli.console import stderr_console, stdout_console
from farm.cli.exit_codes import exit_code_for
from farm.cli.options import FarmOutOpt, RedisOpt, RunOpt
from farm.contract import SPLITS
from farm.errors import FarmError, SettingsError
from farm.operator.views import several_runs

console = stdout_console()
err_console = stderr_console()

#: ``farm eval --split``: one of the dataset's splits.
EvalSplit = Literal[tuple(SPLITS)]  # type: ignore[valid-type]


def _fail(exc: BaseException) -> typer.Exit:
    err_console.print(f"[red]error:[/red] {escape(str(exc))}", highlight=False, soft_wrap=True)
    return typer.Exit(exit_code_for(exc))


def _videos_root(farm_out: Path | None, output_root: str | None) -> Path | str | None:
    """Where the videos are, as the command line says: ``--output-root`` (a path or an
    object-store URL), else the local run's folder ``--farm-out``; None: ask the ledger."""
    from farm.storage.roots import normalize_location

    # A URL here was the option's other meaning once; as a Path it has lost its "//".
    if farm_out is not None and re.match(r"[A-Za-z][A-Za-z0-9+.-]*:/", str(farm_out)):
        raise SettingsError(
            f"--farm-out {farm_out}: that is the folder of a local `farm run`; give an"
            " object store's output root (a URL) with --output-root"
        )
    if output_root:
        return normalize_location(output_root)
    return farm_out


@contextlib.contextmanager
def _exclusions(
    exclusions_file: Path | None,
    redis_url: str | None,
    farm_out: Path | None,
    output_root: str | None,
    run: str | None,
    use_ledger: bool | None,
) -> Iterator[tuple[object, Path | str | None, str | None]]:
    """The exclusion source, the farm output root (a path or an object-store URL) and
    the run name to export.

    A JSON file when given; else the ledger (``--redis``, the local run under
    ``--farm-out``, or ``FARM_REDIS_URL``) unless ``--no-ledger``; else none.
    """
    from farm.export import JsonExclusions, LedgerExclusions, NoExclusions
    from farm.settings import FarmSettings
    from farm.storage.paths import redis_data_dir

    root = _videos_root(farm_out, output_root)
    if exclusions_file is not None:
        if use_ledger:
            raise SettingsError("--exclusions and --ledger exclude each other")
        yield JsonExclusions(exclusions_file), root, run
        return
    local = farm_out is not None and redis_data_dir(farm_out).is_dir()
    want = (
        use_ledger
        if use_ledger is not None
        else bool(redis_url or local or FarmSettings().redis_url)
    )
    if not want:
        yield NoExclusions(), root, run
        return
    from farm.scheduler.connection import connect

    # A local run's ledger only where there is one: with FARM_REDIS_URL set and --farm-out
    # naming a folder without one (a cluster's output root on a shared disk, as this
    # option once also meant), the cluster's ledger is meant.
    conn = connect(redis_url, farm_out if local and not redis_url else None, holder="farm export")
    try:
        ledger = conn.ledger
        if run is None:
            runs = ledger.runs()
            if not runs:
                raise SettingsError(f"the ledger at {conn.source} holds no runs")
            if len(runs) > 1:
                held = f"the ledger at {conn.source} holds several runs"
                raise SettingsError(several_runs(runs, held))
            run = runs[0]
        settings = ledger.get_run(run)
        if settings is None:
            raise SettingsError(f"the ledger at {conn.source} has no run {run!r}")
        yield LedgerExclusions(ledger, run, conn.source), root or settings.output_root, run
    finally:
        conn.close()


@app.command("export")
def export_command(
    out: Annotated[Path, typer.Option("--out", help="Export folder (the 3DPW root for HybrIK).")],
    farm_out: FarmOutOpt = None,
    output_root: Annotated[
        str | None,
        typer.Option(
            "--output-root",
            help="Where the run's videos are, if not where the ledger says (or with"
            " --no-ledger): a path, or s3://bucket/prefix.",
        ),
    ] = None,
    run: RunOpt = None,
    hybrik_json: Annotated[
        list[Path] | None,
        typer.Option(
            "--hybrik-json",
            help="Your HybrIK/I2L 3DPW JSON (repeatable): keep its annotations, do not compute.",
        ),
    ] = None,
    min_frames: Annotated[
        int, typer.Option("--min-frames", min=1, help="Skip videos shorter than this.")
    ] = 1,
    exclusions_file: Annotated[
        Path | None,
        typer.Option("--exclusions", help="Exclusions JSON (instead of the ledger)."),
    ] = None,
    redis_url: RedisOpt = None,
    use_ledger: Annotated[
        bool | None,
        typer.Option("--ledger/--no-ledger", help="Read exclusions and failures from the ledger."),
    ] = None,
    dataset_root: Annotated[
        Path | None,
        typer.Option("--dataset-root", help="3DPW root here (default: the path in each job spec)."),
    ] = None,
    smpl: Annotated[
        Path | None, typer.Option("--smpl", help="SMPL folder here (default: the job specs').")
    ] = None,
    copy: Annotated[
        bool, typer.Option("--copy", help="Copy frames instead of hard-linking.")
    ] = False,
    masks: Annotated[
        bool, typer.Option("--masks/--no-masks", help="Export the blanket masks.")
    ] = True,
    jobs: Annotated[
        int | None,
        typer.Option("--jobs", min=1, help="Processes building videos (default: one per core)."),
    ] = None,
    exclude_suspects: Annotated[
        bool,
        typer.Option(
            "--exclude-suspects",
            help="Leave out the videos the ground-truth check flagged (gt_suspect in their"
            " manifest). Never by default: the check only points at videos to review.",
        ),
    ] = False,
    coco_keypoints: Annotated[
        bool,
        typer.Option(
            "--coco-keypoints",
            help="Also write json/3DPW_<split>_coco_keypoints.json: COCO's 17 keypoints"
            " from the SMPL body, v=1 under the blanket (for mmpose / ViTPose).",
        ),
    ] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the statistics as JSON.")] = False,
) -> None:
    """Write the augmented dataset as a drop-in replacement for 3DPW in HybrIK.

    Progress: a bar with the videos built and an ETA on a terminal (stderr), otherwise
    a line at most every 10 s."""
    from farm.cli.progress import export_progress
    from farm.export import (
        ComputedSource,
        ExportOptions,
        GroundTruthInputs,
        HybrikJsonSource,
        export,
    )
    from farm.export.stats import print_export_report

    try:
        with (
            _exclusions(exclusions_file, redis_url, farm_out, output_root, run, use_ledger) as (
                excl,
                root,
                name,
            ),
            export_progress(err_console) as progress,
        ):
            if root is None:
                raise SettingsError(
                    "give --farm-out DIR (a local run) or --output-root (or --run with a"
                    " ledger that knows it)"
                )
            dataset = GroundTruthInputs(dataset_root, smpl)
            source = (
                HybrikJsonSource(hybrik_json, dataset) if hybrik_json else ComputedSource(dataset)
            )
            options = ExportOptions(
                min_frames=min_frames,
                run=name,
                link="copy" if copy else "hardlink",
                masks=masks,
                jobs=jobs,
                exclude_suspects=exclude_suspects,
                coco_keypoints=coco_keypoints,
            )
            report = export(
                root,
                out,
                source,
                exclusions=excl,  # type: ignore[arg-type]
                options=options,
                progress=progress,
            )
    except (FarmError, OSError) as exc:
        raise _fail(exc) from None
    if as_json:
        print((out / "stats.json").read_text())
    else:
        print_export_report(report, console)


@app.command("eval")
def eval_command(
    predictions: Annotated[
        list[Path],
        typer.Argument(
            help="Predictions files: 3D (farm.evaluate.predictions) or 2D COCO keypoint"
            " results (farm.evaluate.coco_keypoints).",
        ),
    ],
    gt: Annotated[Path, typer.Option("--gt", help="An export folder (farm export --out).")],
    split: Annotated[EvalSplit, typer.Option("--split", help="Which split to score.")] = "test",
    json_out: Annotated[
        Path | None, typer.Option("--json-out", help="Also write the scores as JSON here.")
    ] = None,
) -> None:
    """PA-MPJPE (mm) per predictions file, as the paper's table, plus per-joint errors;
    or, for 2D predictions in COCO's keypoint results format (a JSON list: chosen by
    the files' content), OKS AP, PCK@0.05, PCK@0.2 and NME against the export's COCO
    keypoints (farm export --coco-keypoints), on visible and on occluded keypoints."""
    from farm.evaluate.coco_keypoints import is_keypoint_results

    try:
        kinds = {p: is_keypoint_results(p) for p in predictions}
        if len(set(kinds.values())) > 1:
            two_d = ", ".join(str(p) for p, k in kinds.items() if k)
            raise SettingsError(
                f"give 3D predictions (a blanketgen-predictions object) or 2D COCO keypoint"
                f" results (a JSON list), not both: {two_d} are 2D, the others 3D"
            )
        if all(kinds.values()):
            truth_source, models = _score_2d(predictions, gt, split)
        else:
            truth_source, models = _score_3d(predictions, gt, split)
    except FarmError as exc:
        raise _fail(exc) from None
    if json_out is not None:
        json_out.write_text(
            json.dumps(
                {"split": split, "gt": str(truth_source), "models": [m.to_dict() for m in models]},
                indent=2,
            )
        )


def _score_3d(predictions: list[Path], gt: Path, split: str) -> tuple[Path, list]:
    """PA-MPJPE of 3D predictions, printed as the paper's table."""
    from farm.evaluate import load_ground_truth, load_predictions, score
    from farm.evaluate.report import print_report

    truth = load_ground_truth(gt, split)
    models = [score(load_predictions(p), truth) for p in predictions]
    print_report(models, split, console)
    return truth.source, models


def _score_2d(predictions: list[Path], gt: Path, split: str) -> tuple[Path, list]:
    """OKS AP, PCK and NME of 2D COCO keypoint results, printed as one table."""
    from farm.evaluate.coco_keypoints import load_keypoint_results, load_keypoint_truth
    from farm.evaluate.keypoint_scores import score_keypoints
    from farm.evaluate.report import print_keypoint_report

    truth = load_keypoint_truth(gt, split)
    models = [score_keypoints(load_keypoint_results(p, truth), truth) for p in predictions]
    print_keypoint_report(models, split, console)
    return truth.source, models
