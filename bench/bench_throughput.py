"""CPU-seconds per output frame, end to end, through ``farm run``: one table, one run.

The sample (``farm sample --scenes full``: 1080 x 1920, 3DPW's size, with ``--size
full``; 270 x 480 with ``--size sample``) goes through the farm as a user runs it:
``farm run`` with one local worker, its embedded Redis, a fresh Blender process per
job, compositing, labels and promotion, once per render profile (``--profiles``).

- **CPU**: user + system seconds of the whole ``farm run`` process tree (the kernel's
  rusage of every descendant, reaped ones included: this process is their child
  subreaper, so even an orphan is counted), over the output frames of the run;
- **by stage**: each video's ``meta.json`` timings in CPU seconds (``*_cpu_s``:
  prepare, scene, settle, simulate, render in Blender; composite and labels on the
  worker; Blender's start and imports are its process CPU less its stages); the farm's
  overhead (the ``farm run`` command, Redis, the worker, Celery, promotion: the upload
  of a local output root is a rename) is the measured total less all of them;
- **SSIM** against a converged reference in the blanket's box: for each video the
  first ``--ssim-frames`` frames are rendered again from the same job spec (same seed,
  cloth and scene) with the reference profile (``farm_jobs.reference_profile``:
  ``--samples-ref`` samples, no denoising, no adaptive sampling) and each profile's
  composited frames are scored inside the reference mask's box (+3 % of the width), as
  ``bench/bench_render_quality.py`` does; the reference's CPU is not in the table;
- **projection**: hours for BlanketGen-3DPW's 134,422 frames on 64 cores, at the
  measured cost per frame and with the per-video costs spread over the paper's 105
  frames per video.

    nice -n 10 .venv/bin/python bench/bench_throughput.py [--size full|sample]
        [--profiles paper,lean] (default: every profile) [--frames 8] [--limit 1] [--ssim-frames 2]
        [--samples-ref 1024] [--sequence NAME ...] [--sample ROOT]
        [--reference-dir DIR] [--out DIR] [--json PATH]

Run it niced on a shared machine: CPU seconds do not depend on the priority.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pickle
import platform
import shlex
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from farm_jobs import (
    FULL_H,
    FULL_W,
    SSIM_IMPL,
    blanket_box,
    ensure_sample,
    farm_cmd,
    reference_profile,
    ssim,
    work_folder,
    write_figures,
)
from result_table import result_table
from rich.console import Console
from throughput_figures import (
    DATASET_FRAMES,
    PAPER_FRAMES_PER_VIDEO,
    PROJECTION_CORES,
    RENDER_PHASES,
    STAGES,
    RunSplit,
    first_videos,
    projected_hours,
    run_tree_cpu,
    split_run,
)

from farm.compositing import FRAME_NAME, MASK_DIR, MASK_NAME
from farm.contract import RENDER_PROFILES, JobSpec, JobStage
from farm.sample.defaults import DEFAULT_HEIGHT, DEFAULT_WIDTH
from farm.scene.cloth_track import read_track, write_track
from farm.storage.layout import MANIFEST, VideoManifest
from farm.worker.blender_call import BlenderCall
from farm.worker.execute import execute_job

#: The quality bar of a production profile.
GOAL_SSIM = 0.98
#: The issue's goal for the default profile, CPU seconds per full-size output frame.
GOAL_CPU_S = 10.0


def subjects_per_sequence(dataset: Path) -> dict[str, int]:
    """Each sequence of the sample and its subjects (one video each for a short run)."""
    out = {}
    for pkl in sorted((dataset / "sequenceFiles").glob("*/*.pkl")):
        with pkl.open("rb") as fh:
            out[pkl.stem] = len(pickle.load(fh, encoding="latin1")["poses"])
    return out


def videos_of(out: Path) -> list[tuple[Path, VideoManifest]]:
    """The promoted videos under a run's output root, with their manifests."""
    found = []
    for meta in sorted(out.glob(f"*/*/*/{MANIFEST}")):
        found.append((meta.parent, VideoManifest.model_validate_json(meta.read_text())))
    return found


def reference_video(
    manifest: VideoManifest, root: Path, out: Path, frames: int, samples: int
) -> Path:
    """The first ``frames`` frames of a run's video again, from its own spec (seed,
    scene, cloth), rendered with the reference profile; the video's folder.

    The video's whole job is simulated again (the cloth only: the simulate stage, with
    the video's own frame limit), its cloth track cut to the first ``frames`` frames,
    and those rendered from it (the render stage). A shorter job would not do: the bed
    is fitted to the planned frames (``bed_clearance = "track"``), so a reference job of
    ``frames`` frames lays a different bed, and a different blanket, than the video's.
    """
    video_dir = out / manifest.video
    data = manifest.spec.model_dump()
    # What the reference depends on: the job less its profile (the cloth, scene and
    # seed), the frames and samples; a kept reference of the same is reused.
    key = {k: v for k, v in manifest.spec.model_dump(mode="json").items() if k != "profile"}
    key.update(reference_frames=frames, samples=samples, size=str(root))
    key_file = out / f"{manifest.video}.key.json"
    kept = (video_dir / MANIFEST).is_file() and key_file.is_file()
    if kept and json.loads(key_file.read_text()) == key:
        return video_dir
    shutil.rmtree(video_dir, ignore_errors=True)
    job_dir = out / f"{manifest.video}.job"
    data.update(dataset_root=root / "3DPW", smpl_dir=root / "smpl", output_dir=job_dir)
    whole = JobSpec.model_validate(data)
    job_dir.mkdir(parents=True, exist_ok=True)
    full_track = job_dir / "whole.track.npz"
    sim = whole.for_stage(JobStage.SIMULATE, full_track)
    result = execute_job(sim, video_dir, BlenderCall(log_path=out / f"{manifest.video}.sim.log"))
    if not result.ok:
        raise SystemExit(f"reference simulation of {manifest.video} failed: {result.message}")
    track, _ = read_track(full_track)
    n = min(frames, len(track.frames))
    cut = dataclasses.replace(
        track,
        frames=track.frames[:n],
        vertices=track.vertices[:n],
        min_body_distance_m=track.min_body_distance_m[:n],
        coverage=track.coverage[:n],
        inputs=None if track.inputs is None else track.inputs.head(n),
    )
    head_track = job_dir / "head.track.npz"
    write_track(head_track, cut)
    render = JobSpec.model_validate(
        {**whole.for_stage(JobStage.RENDER, head_track).model_dump(),
         "profile": reference_profile(samples, 0.0)}
    )  # fmt: skip
    result = execute_job(render, video_dir, BlenderCall(log_path=out / f"{manifest.video}.log"))
    if not result.ok:
        raise SystemExit(f"reference of {manifest.video} failed: {result.message}")
    key_file.write_text(json.dumps(key))
    return video_dir


def box_ssim(ref_dir: Path, video_dir: Path, frames: list[int], margin: int) -> list[float]:
    """SSIM of the composited frames in the reference mask's box (+``margin``)."""
    scores = []
    for f in frames:
        mask = cv2.imread(str(ref_dir / MASK_DIR / MASK_NAME.format(frame=f)), 0)
        theirs = video_dir / FRAME_NAME.format(frame=f)
        box = None if mask is None else blanket_box(mask, margin)
        if box is None or not theirs.is_file():
            continue
        y0, y1, x0, x1 = box
        a = cv2.imread(str(ref_dir / FRAME_NAME.format(frame=f)))
        b = cv2.imread(str(theirs))
        if a is None or b is None:  # an unreadable frame is not scored
            continue
        scores.append(ssim(a[y0:y1, x0:x1], b[y0:y1, x0:x1]))
    return scores


def _f(x: float, spec: str = ".2f") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", choices=("full", "sample"), default="full",
                    help=f"full: {FULL_W} x {FULL_H} (3DPW); sample: the sample's"
                         f" {DEFAULT_WIDTH} x {DEFAULT_HEIGHT}")  # fmt: skip
    ap.add_argument("--profiles", default=",".join(RENDER_PROFILES),
                    help="comma-separated render profiles, one farm run each")  # fmt: skip
    ap.add_argument("--frames", type=int, default=8, help="output frames per video (--frames)")
    ap.add_argument("--limit", type=int, default=1, help="videos, at least (whole sequences)")
    ap.add_argument("--sequence", action="append", default=[], help="these sequences instead")
    ap.add_argument("--ssim-frames", type=int, default=2, help="frames per video scored")
    ap.add_argument("--samples-ref", type=int, default=1024, help="reference samples per pixel")
    ap.add_argument("--sample", type=Path, help="an existing sample root (default: write one)")
    ap.add_argument(
        "--reference-dir",
        type=Path,
        help="keep the references here and reuse those of the same job, frames and samples",
    )
    ap.add_argument("--out", type=Path, help="work in this folder and keep it")
    ap.add_argument("--json", type=Path, help="write the figures to this file")
    args = ap.parse_args()
    profiles = [p.strip() for p in args.profiles.split(",") if p.strip()]
    unknown = [p for p in profiles if p not in RENDER_PROFILES]
    if unknown:
        raise SystemExit(f"--profiles: unknown {unknown}; choose from {list(RENDER_PROFILES)}")

    width, height = (FULL_W, FULL_H) if args.size == "full" else (DEFAULT_WIDTH, DEFAULT_HEIGHT)
    console = Console(width=200)
    farm = farm_cmd()
    env = dict(os.environ, COLUMNS="160")
    with work_folder(args.out, "bench_throughput_", console) as work:
        n_sample = max(40, args.frames)
        root = args.sample or work / f"sample-{width}x{height}-{n_sample}"
        ensure_sample(farm, root, n_sample, work / "logs" / "sample.log", (width, height), "full")
        src = cv2.imread(str(next((root / "3DPW" / "imageFiles").glob("*/*.jpg"))))
        height, width = src.shape[:2]
        margin = max(4, round(0.03 * width))
        subjects = subjects_per_sequence(root / "3DPW")
        sequences = args.sequence or first_videos(subjects, args.limit)
        console.print(
            f"sample {root} ({width} x {height}); sequences {', '.join(sequences)}"
            f" ({sum(subjects[s] for s in sequences)} videos), {args.frames} frames each"
        )

        runs: dict[str, dict] = {}
        for name in profiles:
            out = work / "runs" / name
            if out.exists():
                raise SystemExit(f"{out} exists: use a fresh --out")
            cmd = [*farm, "run", str(root / "3DPW"), "--smpl", str(root / "smpl")]
            cmd += ["--out", str(out), "--workers", "1", "--profile", name]
            cmd += ["--frames", str(args.frames)]
            for s in sequences:
                cmd += ["--sequence", s]
            console.print(f"farm run, profile {name} ...")
            (work / "logs").mkdir(parents=True, exist_ok=True)
            tree = run_tree_cpu(cmd, work / "logs" / f"run-{name}.log", env)
            if tree.rc != 0:
                tail = (work / "logs" / f"run-{name}.log").read_text(errors="replace")[-3000:]
                raise SystemExit(f"farm run ({name}) failed (exit {tree.rc}):\n{tail}")
            videos = videos_of(out)
            split = split_run(
                tree.cpu_s,
                [(len(m.frames), m.result.timings.model_dump()) for _, m in videos],
            )
            runs[name] = {"tree": tree, "split": split, "videos": videos, "cmd": cmd}
            console.print(
                f"  {split.videos} videos, {split.frames} frames, {tree.cpu_s:.0f} CPU-s"
                f" ({split.per_frame:.2f} / frame), {tree.wall_s:.0f} s wall,"
                f" {tree.orphans} orphans reaped"
            )

        # -- the reference and the scores ---------------------------------------------------
        ref_out = args.reference_dir or work / "reference"
        ref_out.mkdir(parents=True, exist_ok=True)
        first = runs[profiles[0]]["videos"]
        ref_dirs = {}
        for _, m in first:
            n = min(args.ssim_frames, len(m.frames))
            console.print(f"reference: {m.video}, {n} frames at {args.samples_ref} samples ...")
            ref_dirs[m.video] = reference_video(m, root, ref_out, n, args.samples_ref)
        scores: dict[str, list[float]] = {}
        for name in profiles:
            scores[name] = []
            for video_dir, m in runs[name]["videos"]:
                ref = ref_dirs.get(m.video)
                if ref is None:
                    continue
                ref_frames = [f.frame for f in VideoManifest.model_validate_json(
                    (ref / MANIFEST).read_text()).frames]  # fmt: skip
                scores[name] += box_ssim(ref, video_dir, ref_frames, margin)

        # -- the table ----------------------------------------------------------------------
        def sp(name: str) -> RunSplit:
            return runs[name]["split"]

        def settle(name: str) -> str:
            used = [m.result.settle_frames for _, m in runs[name]["videos"]]
            return _f(float(np.mean(used)), ".1f") if used else "-"

        def stage(s: str) -> Callable[[str], str]:
            return lambda n: f"{_f(sp(n).stage_per_frame(s))} ({_f(100 * sp(n).share(s), '.0f')}%)"

        def phase(ph: str) -> Callable[[str], str]:
            return lambda n: (
                f"{_f(sp(n).phase_per_frame(ph))} ({_f(100 * sp(n).phase_share(ph), '.0f')}%)"
            )

        def ssim_mean(name: str) -> str:
            return _f(float(np.mean(scores[name])), ".4f") if scores[name] else "-"

        def ssim_min(name: str) -> str:
            return f"{_f(min(scores[name], default=math.nan), '.4f')} ({len(scores[name])})"

        at = PAPER_FRAMES_PER_VIDEO
        spec: list[tuple[str, Callable[[str], str]]] = [
            ("videos", lambda n: str(sp(n).videos)),
            ("output frames", lambda n: str(sp(n).frames)),
            ("frames per video", lambda n: _f(sp(n).frames / max(1, sp(n).videos), ".1f")),
            ("settle frames per video", settle),
            ("run CPU-s (whole tree)", lambda n: _f(runs[n]["tree"].cpu_s, ".0f")),
            ("run wall s", lambda n: _f(runs[n]["tree"].wall_s, ".0f")),
            ("CPU-s / output frame", lambda n: _f(sp(n).per_frame)),
            *[(f"  {s} CPU-s / frame (share)", stage(s)) for s in STAGES],
            *[(f"    render: {ph} CPU-s / frame (of render)", phase(ph)) for ph in RENDER_PHASES],
            (f"CPU-s / frame at {at} frames per video", lambda n: _f(sp(n).per_frame_at(at))),
            (f"SSIM in the box, mean (vs {args.samples_ref} spp)", ssim_mean),
            ("SSIM in the box, min (frames)", ssim_min),
            (
                f"hours, {DATASET_FRAMES:,} frames on {PROJECTION_CORES} cores",
                lambda n: _f(projected_hours(sp(n).per_frame), ".1f"),
            ),
            (
                f"  at {at} frames per video",
                lambda n: _f(projected_hours(sp(n).per_frame_at(at)), ".1f"),
            ),
        ]
        rows = [[label, *(fn(n) for n in profiles)] for label, fn in spec]
        title = (
            f"farm run, {width} x {height}, {', '.join(sequences)}, --frames {args.frames},"
            f" 1 worker, CPU render, {os.cpu_count()} cores ({platform.machine()});"
            f" SSIM ({SSIM_IMPL}) in the blanket's box (+{margin} px)"
        )
        console.print(result_table(title, ["", *profiles], rows))
        console.print("command: " + shlex.join([sys.executable, *sys.argv]))
        if args.json:
            write_figures(
                args.json,
                {
                    "size": [width, height],
                    "sequences": sequences,
                    "frames": args.frames,
                    "samples_ref": args.samples_ref,
                    "profiles": {
                        n: {
                            "cpu_s": runs[n]["tree"].cpu_s,
                            "wall_s": runs[n]["tree"].wall_s,
                            "videos": sp(n).videos,
                            "frames": sp(n).frames,
                            "cpu_s_per_frame": sp(n).per_frame,
                            "stages_cpu_s": sp(n).stages,
                            "render_phases_cpu_s": sp(n).render_phases,
                            "ssim": scores[n],
                            "command": runs[n]["cmd"],
                            "timings": {
                                m.video: m.result.timings.model_dump() for _, m in runs[n]["videos"]
                            },  # fmt: skip
                        }
                        for n in profiles
                    },
                },
                console,
            )


if __name__ == "__main__":
    main()
