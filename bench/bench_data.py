"""Times of the data layer, printed as one table.

Each stage is timed in a fresh state where that matters (the body mesh is cached per
process, so it is built first): building the stand-in body, writing the three SMPL
models, writing the sample at the default size and at 3DPW's full 1080x1920,
reading a sequence, evaluating bodies with smplx, and ``prepare_job_inputs``.

    .venv/bin/python bench/bench_data.py [--frames 40] [--full-size-frames 4]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from farm.contract import JobSpec
from farm.dataset.body import BodyModel
from farm.dataset.threedpw import load_sequence
from farm.sample import write_sample
from farm.sample.body_mesh import build_body_mesh
from farm.sample.body_model import write_smpl_models
from farm.scene.job_inputs import prepare_job_inputs


def _timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--full-size-frames", type=int, default=8)
    args = ap.parse_args()
    rows: list[tuple[str, str, str]] = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        mesh, t = _timed(build_body_mesh)
        rows.append(("build body mesh (6890 v, 13776 f)", f"{t:.2f} s", "once per process"))
        _, t = _timed(lambda: write_smpl_models(tmp / "models"))
        size = sum(p.stat().st_size for p in (tmp / "models").iterdir()) / 2**20
        rows.append(("write 3 SMPL models + H36M regressor", f"{t:.2f} s", f"{size:.0f} MiB"))
        info, t = _timed(lambda: write_sample(tmp / "small", n_frames=args.frames))
        rows.append(
            (
                f"write_sample, {args.frames} frames, {info.width}x{info.height}",
                f"{t:.2f} s",
                f"{t / (3 * args.frames) * 1000:.0f} ms per subject-frame (incl. models)",
            )
        )
        n_full = args.full_size_frames
        _, t = _timed(lambda: write_sample(tmp / "full", n_frames=n_full, width=1080, height=1920))
        rows.append((f"write_sample, {n_full} frames, 1080x1920", f"{t:.2f} s", ""))
        path = info.sequence("courtyard_pair_00").path
        seq, t = _timed(lambda: load_sequence(path))
        rows.append(("load_sequence (2 subjects, images checked)", f"{t * 1000:.0f} ms", ""))
        model = BodyModel.from_dir(info.smpl_dir, "m")
        poses = np.random.default_rng(0).normal(0, 0.2, (512, 72))
        _, t = _timed(lambda: model.forward(poses, np.zeros(10)))
        rows.append(
            (
                "BodyModel.forward, 512 frames (float32)",
                f"{t:.2f} s",
                f"{t / 512 * 1000:.2f} ms/frame",
            )
        )
        spec = JobSpec(
            dataset_root=info.dataset_root,
            smpl_dir=info.smpl_dir,
            split="test",
            sequence="courtyard_pair_00",
            subject=0,
            start_frame=0,
            seed=0,
            output_dir=tmp / "job",
        )
        inputs, t = _timed(lambda: prepare_job_inputs(spec))
        mib = inputs.vertices.nbytes / 2**20
        rows.append(
            (
                f"prepare_job_inputs, {inputs.n_frames} frames (float64 bodies)",
                f"{t:.2f} s",
                f"{mib:.1f} MiB of vertices",
            )
        )
        del mesh, seq
    table = Table(title="data layer")
    table.add_column("stage")
    table.add_column("time", justify="right")
    table.add_column("note")
    for r in rows:
        table.add_row(*r)
    Console().print(table)


if __name__ == "__main__":
    main()
