"""Per-frame simulation and render times of the Blender job, printed as one table.

Runs real jobs (``python -m blender_jobs`` through ``farm.worker.execute.execute_job``) on
the generated sample at its full size, with the paper's cloth (75 x 75, 24 settle
frames) and each render profile, and the fast profile with the body driven by shape
keys instead of PC2 + Mesh Cache. A second table times the body drivers alone
(``bench/bench_body.py``) on tracks as long as real 3DPW sequences. The
job inputs are prepared once up front so the figures are Blender's own.

    .venv/bin/python bench/bench_frame_times.py [--frames 3] [--sample DIR] [--scale 1.0]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from farm.contract import (
    ClothSettings,
    JobResult,
    JobSpec,
    RenderProfile,
    SceneSettings,
)
from farm.sample import write_sample
from farm.scene.job_inputs import INPUTS_FILE, prepare_job_inputs
from farm.worker.blender_call import BlenderCall
from farm.worker.execute import execute_job

SEQUENCE = "courtyard_pair_00"


def _case(
    base: JobSpec, work: Path, name: str, profile: RenderProfile, driver: str, frames: int
) -> tuple[str, JobResult, float]:
    out = work / name
    spec = base.model_copy(
        update={
            "output_dir": out / "job",
            "frame_limit": frames,
            "profile": profile,
            "scene": base.scene.model_copy(update={"body_driver": driver}),
        }
    )
    spec.output_dir.mkdir(parents=True)
    shutil.copy(base.output_dir / INPUTS_FILE, spec.output_dir / INPUTS_FILE)
    t0 = time.perf_counter()
    result = execute_job(spec, out / "video", BlenderCall(log_path=out / "job.log"))
    wall = time.perf_counter() - t0
    if not result.ok:
        raise SystemExit(f"{name}: job failed: {result.message}")
    return name, result, wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=3, help="output frames per job")
    ap.add_argument("--sample", type=Path, help="an existing sample root (default: write one)")
    ap.add_argument("--scale", type=float, default=1.0, help="render resolution scale")
    ap.add_argument("--keep", action="store_true", help="keep the work folder")
    ap.add_argument("--only", choices=("jobs", "drivers"), help="run one of the two tables")
    args = ap.parse_args()

    work = Path(tempfile.mkdtemp(prefix="bench_frames_"))
    console = Console(width=160)
    try:
        t0 = time.perf_counter()
        root = args.sample or work / "sample"
        if args.sample is None:
            write_sample(root)  # the sample's full size
        dataset_root, smpl_dir = root / "3DPW", root / "smpl"
        split = next(
            p.parent.name for p in (dataset_root / "sequenceFiles").glob(f"*/{SEQUENCE}.pkl")
        )
        base = JobSpec(
            dataset_root=dataset_root,
            smpl_dir=smpl_dir,
            split=split,
            sequence=SEQUENCE,
            subject=0,
            start_frame=0,
            seed=1,
            scene=SceneSettings(cloth=ClothSettings()),  # the paper's 75 x 75, 24 settle
            output_dir=work / "prepared",
        )
        base.output_dir.mkdir(parents=True)
        inputs = prepare_job_inputs(base)
        inputs.save(base.output_dir / INPUTS_FILE)
        prepare_s = time.perf_counter() - t0
        size = f"{inputs.width}x{inputs.height}"
        console.print(f"sample ready and job inputs prepared in {prepare_s:.1f} s")

        def profile(name: str) -> RenderProfile:
            p = RenderProfile.named(name)
            return p.model_copy(update={"resolution_scale": args.scale})

        cases = [
            ("paper profile, mesh cache", profile("paper"), "mesh_cache"),
            ("fast profile, mesh cache", profile("fast"), "mesh_cache"),
            ("fast profile, shape keys", profile("fast"), "shape_keys"),
        ]
        rows = []
        if args.only == "drivers":
            cases = []
        for i, (name, prof, driver) in enumerate(cases):
            console.print(f"running: {name} ({args.frames} frames) ...")
            rows.append(_case(base, work, f"case{i}", prof, driver, args.frames)[1:] + (name,))

        cores = os.cpu_count()
        cloth = base.scene.cloth
        table = Table(
            title=(
                f"Blender job per-frame times: sample {size} x scale {args.scale}, cloth"
                f" {cloth.grid}x{cloth.grid}, {cloth.settle_frames} settle frames,"
                f" {args.frames} output frames, {cores} CPU cores, CPU render"
            )
        )
        for col in (
            "case",
            "frames",
            "stop reason",
            "scene s",
            "settle s/frame",
            "simulate s/frame",
            "render s/frame",
            "composite s/frame",
            "job wall s",
        ):
            table.add_column(col, justify="left" if col == "case" else "right")
        for result, wall, name in rows:
            n = max(1, len(result.frames_written))
            t = result.timings
            table.add_row(
                name,
                str(len(result.frames_written)),
                result.stop_reason.value,
                f"{t.scene_s:.2f}",
                f"{t.settle_s / max(1, cloth.settle_frames):.3f}",
                f"{result.per_frame_simulate_s:.3f}",
                f"{result.per_frame_render_s:.2f}",
                f"{t.composite_s / n:.3f}",
                f"{wall:.1f}",
            )
        if rows:
            console.print(table)
        if args.only == "jobs":
            return

        drivers = Table(title="Body driver alone (no cloth): build and per-frame evaluation")
        for col in ("driver", "track frames", "build s", "eval ms/frame", "peak MB"):
            drivers.add_column(col, justify="left" if col == "driver" else "right")
        for n in (40, 400, 1200):
            for driver in ("mesh_cache", "shape_keys"):
                cmd = [sys.executable, str(Path(__file__).with_name("bench_body.py")),
                       str(base.output_dir / INPUTS_FILE), driver, str(n)]  # fmt: skip
                out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
                row = json.loads(out.strip().splitlines()[-1])
                drivers.add_row(
                    driver,
                    str(n),
                    f"{row['build_s']:.2f}",
                    f"{row['eval_ms']:.1f}",
                    f"{row['peak_mb']:.0f}",
                )
        console.print(drivers)
    finally:
        if args.keep:
            console.print(f"work folder kept: {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
