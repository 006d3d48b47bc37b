"""``farm sample``: write a small dataset in the exact 3DPW and SMPL formats."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from farm.cli.app import app
from farm.cli.console import stdout_console
from farm.sample.defaults import DEFAULT_FRAMES, DEFAULT_HEIGHT, DEFAULT_WIDTH

console = stdout_console()

#: ``--displace-gt``'s form (farm.sample.displace.DISPLACE_FORM, repeated here so that
#: ``farm --help`` imports neither scipy nor the generator).
DISPLACE_METAVAR = "SEQUENCE:SUBJECT:FIRST-LAST:DX,DY,DZ[:DEG]"


@app.command("sample")
def sample_command(
    out: Annotated[Path, typer.Argument(help="Folder to write 3DPW/ and smpl/ into.")],
    frames: Annotated[
        int, typer.Option("--frames", min=8, help="Frames per sequence (30 Hz).")
    ] = DEFAULT_FRAMES,
    width: Annotated[int, typer.Option("--width", min=64, help="Image width.")] = DEFAULT_WIDTH,
    height: Annotated[int, typer.Option("--height", min=64, help="Image height.")] = DEFAULT_HEIGHT,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Random seed (betas, camera).")] = 0,
    scenes: Annotated[
        str,
        typer.Option(
            "--scenes",
            help="Which sequences: default (a walking pair, one walker), full (also a calm"
            " subject square to the camera and one sideways), calm (only those two),"
            " bed (two patients lying in bed, each seen from high at the foot of the bed),"
            " full_bed (full and bed).",
        ),
    ] = "default",
    displace_gt: Annotated[
        list[str] | None,
        typer.Option(
            "--displace-gt",
            metavar=DISPLACE_METAVAR,
            help="Move a subject's stored ground truth (trans, global orientation,"
            " jointPositions, the 60 Hz arrays) over frames FIRST-LAST (inclusive) by a"
            " world shift in metres (y up) and optionally DEG degrees about the vertical"
            " through the pelvis; the images and poses2d keep the true person, so the"
            " ground-truth check has an error to find. Repeatable. Example:"
            " courtyard_pair_00:1:50-69:0.3,0,0:20",
        ),
    ] = None,
) -> None:
    """Generate sample sequences, frames and SMPL models (no licensed data needed)."""
    from farm.sample.displace import DisplacementError, GtDisplacement

    try:
        displace = [GtDisplacement.parse(text) for text in displace_gt or ()]
    except DisplacementError as exc:
        raise typer.BadParameter(str(exc), param_hint="--displace-gt") from exc

    from farm.sample import write_sample

    started = time.perf_counter()
    try:
        info = write_sample(
            out,
            n_frames=frames,
            width=width,
            height=height,
            seed=seed,
            scenes=scenes,
            displace=displace,
        )
    except DisplacementError as exc:
        raise typer.BadParameter(str(exc), param_hint="--displace-gt") from exc
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--scenes") from exc
    elapsed = time.perf_counter() - started
    console.print(f"sample written to {info.root} in {elapsed:.1f} s")
    for seq in info.sequences:
        invalid = "; ".join(
            f"subject {i} frames {f[0]}-{f[-1]}" for i, f in enumerate(seq.invalid_frames) if f
        )
        genders = ", ".join(f"s{i} {g}" for i, g in enumerate(seq.genders))
        console.print(
            f"  {seq.split}/{seq.name}: {seq.n_subjects} subject(s) ({genders}),"
            f" {info.n_frames} frames at {info.width}x{info.height},"
            f" invalid camera poses: {invalid or 'none'}",
            soft_wrap=True,
        )
    for d in info.displaced:
        console.print(f"  ground truth displaced: {d.describe()}", soft_wrap=True)
    if info.displaced:
        console.print(f"  (recorded in {info.root / 'displaced_ground_truth.json'})")
    console.print(f"3DPW root: {info.dataset_root}")
    console.print(f"  sequence files: {info.dataset_root / 'sequenceFiles'}/<split>/<sequence>.pkl")
    console.print(f"  frames: {info.dataset_root / 'imageFiles'}/<sequence>/image_XXXXX.jpg")
    console.print(f"SMPL models: {info.smpl_dir}")
    for name, path in info.smpl_files.items():
        console.print(f"  {name}: {path.name}")
