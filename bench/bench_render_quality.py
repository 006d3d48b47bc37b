"""Render quality against render time: each profile beside a converged reference.

One job of the generated sample (``farm sample``: 270 x 480 by default, ``--full-size``
for 3DPW's real 1080 x 1920 frames) is simulated ONCE (``farm job --stage simulate``),
and every profile renders the video from that same cloth track (``farm job --stage
render``), so each profile sees exactly the same blanket, frame for frame; only Cycles
differs. The profiles:

- ``reference``: the ``paper`` profile's settings with ``--samples-ref`` samples per
  pixel (at least 2048 for a real run), no time limit, no denoising and no adaptive
  sampling (``--ref-adaptive 0``: every pixel gets every sample), rendered inside the
  blanket's projected box only (exact: outside it the render is empty), given to ``farm job``
  as the ``[render]`` table of a ``--config`` file;
- ``paper``, ``balanced`` and ``fast`` (``farm.contract.RENDER_PROFILES``), and any
  ``--profile`` given: a profile name, or a TOML file whose ``[render]`` table is a
  candidate profile (the keys of ``examples/run.toml``).

Per profile: render seconds per output frame (the job's ``timings.render_s`` over its
frames: Cycles alone, not Blender's start or the scene build), the speed-up over
``paper``, the same in CPU seconds of all of Blender's threads (``render_cpu_s``: on a
machine other work shares, wall seconds rise with that work, CPU seconds much less),
and the SSIM (Wang et al. 2004: Gaussian window, sigma 1.5, colour, over the three
channels; scikit-image's when installed, else the same formula with OpenCV)
against the reference, on the composited frames (``image_<frame>.jpg``, what the
dataset ships) inside the blanket's box: the bounding box of the reference's mask
(``masks/image_<frame>.png`` > 50 %) with a margin. Outside the blanket every profile
composites the same photo, so the box keeps the score about the blanket. The
reference itself still has a little noise (no denoiser), so a denoised profile cannot
reach 1.0. The goal checked: a profile with at least 20 x less render time per frame
than ``paper`` and a mean SSIM >= 0.98.

    .venv/bin/python bench/bench_render_quality.py [--frames 3] [--grid 75]
        [--samples-ref 2048] [--profile NAME|FILE.toml ...] [--full-size]
        [--out DIR [--reuse]] [--json PATH]

With ``--out DIR --reuse`` a second run keeps what the first one made with the same
inputs: the cloth track (same sample, frames, grid, seed and settle) and every render
whose profile is unchanged (``case.json`` beside each render records both) -- so trying
a candidate profile costs its own render, not another reference. Timings of reused
renders are the earlier run's: for the final table, run without ``--reuse``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from farm_jobs import (
    FULL_H,
    FULL_W,
    SEQUENCE,
    SSIM_IMPL,
    VIDEO,
    add_job_bench_options,
    blanket_box,
    cloth_toml,
    ensure_sample,
    farm_cmd,
    job_args,
    psnr,
    reference_profile,
    run_logged,
    ssim,
    toml_table,
    video_result,
    work_folder,
    work_result,
    write_figures,
)
from rich.console import Console
from rich.table import Table

from farm.compositing import FRAME_NAME, MASK_DIR, MASK_NAME
from farm.contract import RENDER_PROFILES, JobResult, RenderProfile
from farm.sample.defaults import DEFAULT_HEIGHT, DEFAULT_WIDTH
from farm.scheduler.run_config import load_run_config

#: The goal: this many times less render time per frame than ``paper`` ...
GOAL_SPEEDUP = 20.0
#: ... at this mean SSIM against the reference, or better.
GOAL_SSIM = 0.98


# -- farm job ------------------------------------------------------------------------------


@dataclass
class Case:
    """One profile to render: how ``farm job`` is told, and what it is."""

    label: str
    profile: RenderProfile
    via_config: bool  # a [render] table in the --config file (else --profile NAME)
    result: JobResult | None = None
    wall_s: float = 0.0
    video_dir: Path | None = None
    ssim: list[float] = field(default_factory=list)
    psnr: list[float] = field(default_factory=list)

    @property
    def frames(self) -> int:
        return len(self.result.frames_written) if self.result else 0

    @property
    def render_per_frame(self) -> float:
        return self.result.timings.render_s / max(1, self.frames) if self.result else math.nan

    @property
    def render_cpu_per_frame(self) -> float:
        """CPU seconds of all of Blender's threads: what the render costs on a machine
        other work shares (the wall seconds then depend on that work)."""
        if not self.result or not self.result.timings.render_cpu_s:
            return math.nan
        return self.result.timings.render_cpu_s / max(1, self.frames)


def extra_case(spec: str, taken: set[str]) -> Case:
    if spec in RENDER_PROFILES:
        return Case(spec, RenderProfile.named(spec), via_config=False)
    path = Path(spec)
    if not path.is_file():
        raise SystemExit(
            f"--profile {spec!r}: neither a profile ({', '.join(RENDER_PROFILES)}) nor a file"
        )
    render = load_run_config(path).render
    if render is None:
        raise SystemExit(f"--profile {spec}: the file has no [render] table")
    label = render.name if render.name not in taken else path.stem
    return Case(label, render, via_config=True)


def score(ref: Case, case: Case, margin: int) -> None:
    assert ref.result is not None and case.result is not None
    assert ref.video_dir is not None and case.video_dir is not None
    for f in ref.result.frames_written:
        if f not in case.result.frames_written:
            continue
        mask = cv2.imread(str(ref.video_dir / MASK_DIR / MASK_NAME.format(frame=f)), 0)
        box = blanket_box(mask, margin)
        if box is None:
            continue
        y0, y1, x0, x1 = box
        a = cv2.imread(str(ref.video_dir / FRAME_NAME.format(frame=f)))[y0:y1, x0:x1]
        b = cv2.imread(str(case.video_dir / FRAME_NAME.format(frame=f)))[y0:y1, x0:x1]
        case.ssim.append(ssim(a, b))
        case.psnr.append(psnr(a, b))


#: Beside each render (and the simulation): the inputs it was made from, for --reuse.
CASE_FILE = "case.json"


def _record(out: Path, key: dict[str, object]) -> None:
    (out / CASE_FILE).write_text(json.dumps(key, sort_keys=True))


def _profile_key(profile: RenderProfile) -> dict[str, object]:
    """A profile as --reuse compares it: the fields set away from their defaults (so a
    render stays reusable when a later version adds fields with defaults)."""
    return profile.model_dump(mode="json", exclude_defaults=True)


def _reusable(out: Path, key: dict[str, object]) -> bool:
    """Whether ``out`` holds a finished render (or simulation) of exactly these inputs."""
    try:
        return json.loads((out / CASE_FILE).read_text()) == json.loads(json.dumps(key))
    except (OSError, ValueError):
        return False


def _mean(xs: list[float]) -> float:
    return float(np.mean(xs)) if xs else math.nan


def _fmt(x: float, spec: str) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=3, help="output frames of the video")
    ap.add_argument("--grid", type=int, default=75, help="blanket grid (paper: 75)")
    ap.add_argument(
        "--samples-ref", type=int, default=2048, help="reference samples per pixel (>= 2048)"
    )
    ap.add_argument(
        "--ref-adaptive",
        type=float,
        default=0.0,
        help="reference's adaptive-sampling threshold (0: off; the paper's is 0.01)",
    )
    ap.add_argument(
        "--profile",
        action="append",
        default=[],
        metavar="NAME|FILE.toml",
        help="another profile: a name, or a TOML file with a [render] table (repeatable)",
    )
    ap.add_argument(
        "--full-size", action="store_true", help=f"a {FULL_W} x {FULL_H} sample (3DPW's size)"
    )
    ap.add_argument("--settle", type=int, help="settle frames, at least (default: the paper's 24)")
    ap.add_argument("--settle-max", type=int, help="settle frames, at most (default 72)")
    ap.add_argument("--seed", type=int, default=1, help="the job's seed (blanket colour)")
    ap.add_argument(
        "--margin", type=int, help="pixels around the blanket's box (default: 3%% of the width)"
    )
    ap.add_argument(
        "--reuse",
        action="store_true",
        help="with --out: keep the track and every render whose inputs are unchanged",
    )
    add_job_bench_options(ap)
    args = ap.parse_args()
    if args.reuse and not args.out:
        raise SystemExit("--reuse needs --out DIR (the folder an earlier run kept)")
    if args.samples_ref < 2048:
        print(f"note: --samples-ref {args.samples_ref} < 2048: not a converged reference")

    width, height = (FULL_W, FULL_H) if args.full_size else (DEFAULT_WIDTH, DEFAULT_HEIGHT)
    console = Console(width=200)
    farm = farm_cmd()
    with work_folder(args.out, "bench_quality_", console) as work:
        # -- the sample --------------------------------------------------------------------
        root = args.sample or work / f"sample-{width}x{height}-{max(8, args.frames)}"
        sample_s = ensure_sample(
            farm, root, max(8, args.frames), work / "logs" / "sample.log", (width, height)
        )
        src = cv2.imread(str(next((root / "3DPW" / "imageFiles" / SEQUENCE).glob("*.jpg"))))
        height, width = src.shape[:2]
        margin = args.margin if args.margin is not None else max(4, round(0.03 * width))
        console.print(f"sample {root} ({width} x {height}) ready ({sample_s:.0f} s)")

        # -- the configs: the cloth for all, the reference's [render] ------------------------
        cfg_dir = work / "configs"
        cfg_dir.mkdir(exist_ok=True)
        cloth_cfg = cloth_toml(args.settle, args.settle_max)
        base_cfg = cfg_dir / "cloth.toml"
        base_cfg.write_text(cloth_cfg)

        cases = [
            Case("reference", reference_profile(args.samples_ref, args.ref_adaptive), True),
            Case("paper", RenderProfile.named("paper"), via_config=False),
            Case("balanced", RenderProfile.named("balanced"), via_config=False),
            Case("fast", RenderProfile.named("fast"), via_config=False),
        ]
        for spec in args.profile:
            if spec in ("paper", "balanced", "fast"):
                continue
            cases.append(extra_case(spec, {c.label for c in cases}))

        common = job_args(root, args.frames, args.grid, args.seed, args.device)
        track = work / "track.npz"

        # -- simulate once -----------------------------------------------------------------
        sim_out = work / "simulate"
        sim_key = {"common": common, "cloth": cloth_cfg}
        sim_wall = math.nan
        if not (args.reuse and _reusable(sim_out, sim_key) and track.is_file()):
            shutil.rmtree(sim_out, ignore_errors=True)
            track.unlink(missing_ok=True)
            console.print(f"simulating once: grid {args.grid}, {args.frames} frames ...")
            cmd = [*farm, "job", *common, "--out", str(sim_out), "--config", str(base_cfg)]
            cmd += ["--profile", "fast", "--stage", "simulate", "--track", str(track)]
            sim_wall = run_logged(cmd, work / "logs" / "simulate.log", "simulate")
            _record(sim_out, sim_key)
        else:
            console.print(f"reusing the cloth track {track}")
        track_sha = hashlib.sha256(track.read_bytes()).hexdigest()
        sim = work_result(sim_out)
        if not sim.frames_written:
            raise SystemExit(f"the simulation kept no frame ({sim.stop_reason}): {sim.message}")
        console.print(
            f"  {len(sim.frames_written)} frames ({sim.stop_reason.value}), {sim_wall:.0f} s"
        )

        # -- render every profile from that track -----------------------------------------
        for case in cases:
            out = work / case.label
            key = {"track": track_sha, "profile": _profile_key(case.profile)}
            if args.reuse and _reusable(out, key):
                case.result, case.video_dir = video_result(out, VIDEO)
                case.wall_s = math.nan
                console.print(f"reusing {case.label}: {case.render_per_frame:.2f} s/frame")
                continue
            shutil.rmtree(out, ignore_errors=True)
            cmd = [*farm, "job", *common, "--out", str(out), "--stage", "render"]
            cmd += ["--track", str(track)]
            if case.via_config:
                cfg = cfg_dir / f"{case.label}.toml"
                render = case.profile.model_dump(mode="json")
                cfg.write_text(cloth_cfg + "\n" + toml_table("render", render))
                cmd += ["--config", str(cfg)]
            else:
                cmd += ["--config", str(base_cfg), "--profile", case.label]
            console.print(f"rendering: {case.label} ...")
            case.wall_s = run_logged(cmd, work / "logs" / f"{case.label}.log", case.label)
            case.result, case.video_dir = video_result(out, VIDEO)
            _record(out, key)
            console.print(
                f"  {case.frames} frames, {case.render_per_frame:.2f} s/frame render,"
                f" {case.wall_s:.0f} s job"
            )

        ref = cases[0]
        for case in cases:
            score(ref, case, margin)
        paper = next(c for c in cases if c.label == "paper")

        # -- the table: one column per profile ----------------------------------------------
        console.print(
            f"[bold]Render quality vs time[/bold]: {SEQUENCE} subject 0, {width} x {height},"
            f" grid {args.grid}, {ref.frames} frames simulated once, device {args.device},"
            f" {os.cpu_count()} CPU cores; SSIM ({SSIM_IMPL}) against the reference on the"
            f" composited frames, in the blanket's box (+{margin} px)"
        )
        table = Table(
            title="one column per profile, all from one cloth track", title_justify="left"
        )
        table.add_column("")
        for c in cases:
            table.add_column(c.label, justify="right")
        rows: list[tuple[str, list[str]]] = []

        def row(name: str, values: list[str]) -> None:
            rows.append((name, values))

        row("max samples", [str(c.profile.max_samples) for c in cases])
        row(
            "time limit s",
            [f"{c.profile.time_limit_s:g}" if c.profile.time_limit_s else "none" for c in cases],
        )
        row(
            "adaptive threshold",
            [f"{c.profile.adaptive_threshold:g}" if c.profile.adaptive_threshold else "off"
             for c in cases],
        )  # fmt: skip
        row(
            "denoise",
            [c.profile.denoise_quality.lower() if c.profile.denoise else "no" for c in cases],
        )
        row("resolution scale", [f"{c.profile.resolution_scale:g}" for c in cases])
        row("border render", ["yes" if c.profile.crop_to_blanket else "no" for c in cases])
        row("frames", [str(c.frames) for c in cases])
        row("render s / frame", [f"{c.render_per_frame:.2f}" for c in cases])
        speedup = {c.label: paper.render_per_frame / c.render_per_frame for c in cases}
        row("speed-up vs paper", [f"{speedup[c.label]:.1f}x" for c in cases])
        row("render CPU s / frame", [_fmt(c.render_cpu_per_frame, ".2f") for c in cases])
        row(
            "CPU speed-up vs paper",
            [_fmt(paper.render_cpu_per_frame / c.render_cpu_per_frame, ".1f") + "x"
             for c in cases],
        )  # fmt: skip
        row("SSIM mean", [_fmt(_mean(c.ssim), ".4f") for c in cases])
        row("SSIM min", [_fmt(min(c.ssim, default=math.nan), ".4f") for c in cases])
        row("PSNR dB (mean)", [_fmt(_mean(c.psnr), ".1f") for c in cases])
        row("job wall s", [f"{c.wall_s:.1f}" for c in cases])
        goal: dict[str, bool] = {}
        for c in cases:
            if c.label not in ("reference", "paper"):
                goal[c.label] = (
                    speedup[c.label] >= GOAL_SPEEDUP and _mean(c.ssim) >= GOAL_SSIM
                )  # NaN SSIM fails
        row(
            f"goal: >= {GOAL_SPEEDUP:g}x, SSIM >= {GOAL_SSIM}",
            [("PASS" if goal[c.label] else "fail") if c.label in goal else "-" for c in cases],
        )
        for name, values in rows:
            table.add_row(name, *values)
        console.print(table)
        winners = [k for k, ok in goal.items() if ok]
        console.print(
            f"goal (a profile with >= {GOAL_SPEEDUP:g}x less render time per frame than"
            f" paper and mean SSIM >= {GOAL_SSIM}): "
            + (f"holds for {', '.join(winners)}" if winners else "not met by any profile")
        )
        if not math.isnan(sim_wall):
            console.print(f"simulation (once, shared): {sim_wall:.1f} s wall")

        if args.json:
            figures = {
                "settings": {
                    "sequence": SEQUENCE,
                    "width": width,
                    "height": height,
                    "frames": args.frames,
                    "grid": args.grid,
                    "samples_ref": args.samples_ref,
                    "ref_adaptive": args.ref_adaptive,
                    "device": args.device,
                    "cpu_count": os.cpu_count(),
                    "margin_px": margin,
                    "ssim": SSIM_IMPL,
                    "seed": args.seed,
                },
                "simulate_wall_s": sim_wall,
                "profiles": {
                    c.label: {
                        "profile": c.profile.model_dump(mode="json"),
                        "frames": c.result.frames_written if c.result else [],
                        "render_s": c.result.timings.render_s if c.result else None,
                        "render_s_per_frame": c.render_per_frame,
                        "render_cpu_s_per_frame": c.render_cpu_per_frame,
                        "speedup_vs_paper": speedup[c.label],
                        "ssim": c.ssim,
                        "ssim_mean": _mean(c.ssim),
                        "psnr_db": c.psnr,
                        "job_wall_s": c.wall_s,
                        "timings": c.result.timings.model_dump() if c.result else None,
                    }
                    for c in cases
                },
                "goal": {
                    "speedup": GOAL_SPEEDUP,
                    "ssim": GOAL_SSIM,
                    "per_profile": goal,
                    "holds": bool(winners),
                },
            }
            write_figures(args.json, figures, console)


if __name__ == "__main__":
    main()
