"""Worker-seconds per output frame: simulate and render in one process, or split.

One job of the generated sample, the same seed, three ways:

- ``combined``: ``farm job`` (``--stage all``), one process;
- ``split``: ``farm job --stage simulate`` (the cloth track), then ``--stage render``;
- ``K variants``: that one simulation rendered K times (``--variant 0..K-1``, each its
  own seed and colour): what the stage split is for.

Each ``farm job`` process is timed from outside (``time.perf_counter`` around the
subprocess: Python and Blender start, job inputs, scene build, settle, cache write or
read, Cycles, compositing, labels, promotion: what a worker spends), and its stage
timings are read from its result (``prepare_s`` ... ``composite_s``: the promoted
video's ``meta.json``, the simulation's ``result.json``). The hand-off between the
stages is timed apart with ``farm.scene.cloth_track.write_track``/``read_track`` on
the track the simulation wrote (best of 3). The split video is compared with the
combined one, frame by frame (variant 0 has the combined job's seed: they should be
the same pixels). A last table compares the track's ``.npz`` with a PC2 point cache
(32-byte header, float32 xyz, as ``blender_jobs/body.py``'s ``write_pc2``) at a
realistic size (``--format-grid`` 64, ``--format-frames`` 500).

Goals (pass/fail): the render stage at most 1/3 of the simulate stage per frame (on
CPU); the hand-off at most 5 % of the simulate stage; K = 4 variants at most 2 x one
combined video's worker-seconds.

    .venv/bin/python bench/bench_stages.py [--frames 12] [--grid 75] [--variants 4]
        [--profile fast] [--out DIR] [--json PATH]
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from farm_jobs import (
    FULL_H,
    FULL_W,
    SEQUENCE,
    VIDEO,
    add_job_bench_options,
    add_profile_options,
    ensure_sample,
    farm_cmd,
    profile_job_args,
    promoted_result,
    run_logged,
    ssim,
    work_folder,
    work_result,
    write_figures,
)
from rich.console import Console
from rich.table import Table

from farm.compositing import FRAME_NAME, MASK_DIR, MASK_NAME
from farm.contract import JobResult
from farm.scene.cloth_track import ClothTrack, read_track, write_track

STAGES = ("prepare_s", "scene_s", "settle_s", "simulate_s", "render_s", "composite_s")
PC2_MAGIC = b"POINTCACHE2\0"  # blender_jobs.body.PC2_MAGIC (that module needs bpy)

#: The goals: render stage <= this share of the simulate stage, per frame ...
GOAL_RENDER_SHARE = 1 / 3
#: ... hand-off <= this share of the simulate stage ...
GOAL_HANDOFF_SHARE = 0.05
#: ... and K = 4 variants <= this many combined videos' worker-seconds.
GOAL_VARIANTS_FACTOR = 2.0
GOAL_VARIANTS_K = 4


# -- farm job processes --------------------------------------------------------------------


@dataclass
class Proc:
    """One ``farm job`` process: what it was, its wall-clock and its result."""

    what: str
    wall_s: float
    result: JobResult
    video_dir: Path | None = None  # the promoted video (None for a simulation)

    @property
    def frames(self) -> int:
        return len(self.result.frames_written)


def video_proc(what: str, wall: float, out: Path, video: str) -> Proc:
    """A render (or combined) job's process: its result from the promoted video's
    ``meta.json``, which has the compositing time ``result.json`` lacks."""
    return Proc(what, wall, *promoted_result(out, video))


@dataclass
class Route:
    """One way of making videos: its processes and the videos' frames."""

    name: str
    procs: list[Proc]
    videos: int
    handoff_s: float = 0.0  # track writes and reads, timed apart
    notes: dict[str, float] = field(default_factory=dict)

    @property
    def worker_s(self) -> float:
        return sum(p.wall_s for p in self.procs)

    @property
    def output_frames(self) -> int:
        return sum(p.frames for p in self.procs if p.video_dir is not None)

    def stage(self, key: str) -> float:
        return sum(getattr(p.result.timings, key) for p in self.procs)

    def wall_of(self, kind: str) -> float:
        return sum(p.wall_s for p in self.procs if p.what.startswith(kind))


# -- track formats -------------------------------------------------------------------------


def write_pc2(path: Path, frames: np.ndarray, *, fsync: bool = False) -> None:
    """As ``blender_jobs.body.write_pc2``: header, float32 xyz, beside then renamed."""
    frames = np.ascontiguousarray(frames, dtype="<f4")
    n_frames, n_verts, _ = frames.shape
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as fh:
        fh.write(struct.pack("<12siiffi", PC2_MAGIC, 1, n_verts, 0.0, 1.0, n_frames))
        fh.write(frames.tobytes())
        if fsync:
            fh.flush()
            os.fsync(fh.fileno())
    tmp.replace(path)


def read_pc2(path: Path) -> np.ndarray:
    with path.open("rb") as fh:
        magic, _, n_verts, _, _, n_frames = struct.unpack("<12siiffi", fh.read(32))
        if magic != PC2_MAGIC:
            raise ValueError(f"{path}: not a PC2 file")
        data = np.fromfile(fh, dtype="<f4", count=n_frames * n_verts * 3)
    return data.reshape(n_frames, n_verts, 3)


def best_of(n: int, fn: Callable[[], object]) -> float:
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def synthetic_track(grid: int, frames: int) -> ClothTrack:
    """A blanket's worth of vertices: a grid in metres, drifting a little per frame."""
    rng = np.random.default_rng(0)
    u = np.linspace(-0.75, 0.75, grid + 1, dtype=np.float32)
    x, y = np.meshgrid(u, u * 0.8)
    base = np.stack([x.ravel(), y.ravel(), np.full(x.size, 2.5, np.float32)], axis=1)
    drift = np.cumsum(rng.normal(0, 1e-3, (frames, 1, 3)), axis=0).astype(np.float32)
    noise = rng.normal(0, 1e-3, (frames, base.shape[0], 3)).astype(np.float32)
    return ClothTrack(
        video="bench_s0_f00000", spec_digest="bench", grid=grid, width_m=1.5, length_m=1.2,
        frames=np.arange(frames, dtype=np.int32), vertices=base[None] + drift + noise,
        min_body_distance_m=np.full(frames, 0.01, np.float32),
        coverage=np.full(frames, 0.6, np.float32), settle_frames=24, settle_residual_m_s=0.05,
        stop_reason="frame_limit", stop_frame=frames, message="",
    )  # fmt: skip


def format_table(grid: int, frames: int, folder: Path) -> tuple[Table, dict]:
    track = synthetic_track(grid, frames)
    npz, pc2 = folder / "track.npz", folder / "track.pc2"
    figures = {
        "npz (write_track: sha256, fsync)": {
            "write_s": best_of(3, lambda: write_track(npz, track)),
            "read_s": best_of(3, lambda: read_track(npz)),
            "bytes": npz.stat().st_size,
        },
        "PC2 (as write_pc2)": {
            "write_s": best_of(3, lambda: write_pc2(pc2, track.vertices)),
            "read_s": best_of(3, lambda: read_pc2(pc2)),
            "bytes": pc2.stat().st_size,
        },
    }
    write_pc2(pc2, track.vertices, fsync=True)
    figures["PC2 + fsync"] = {
        "write_s": best_of(3, lambda: write_pc2(pc2, track.vertices, fsync=True)),
        "read_s": figures["PC2 (as write_pc2)"]["read_s"],
        "bytes": pc2.stat().st_size,
    }
    if not np.array_equal(read_pc2(pc2), track.vertices):
        raise SystemExit("PC2 round trip changed the vertices")
    t = Table(
        title=f"track file formats: grid {grid} ({(grid + 1) ** 2} vertices), {frames} frames,"
        " best of 3",
        title_justify="left",
    )
    t.add_column("")
    for name in figures:
        t.add_column(name, justify="right")
    raw = track.vertices.nbytes
    t.add_row("size MB", *(f"{f['bytes'] / 1e6:.2f}" for f in figures.values()))
    t.add_row("size / raw float32", *(f"{f['bytes'] / raw:.4f}" for f in figures.values()))
    t.add_row("write ms", *(f"{f['write_s'] * 1e3:.1f}" for f in figures.values()))
    t.add_row("read ms", *(f"{f['read_s'] * 1e3:.1f}" for f in figures.values()))
    t.add_row("checksummed", "yes", "no", "no")
    return t, {"grid": grid, "frames": frames, "raw_bytes": raw, "formats": figures}


# -- frames --------------------------------------------------------------------------------


def compare_frames(a: Proc, b: Proc) -> dict:
    """Pixel differences of two videos' frames and masks, frame by frame."""
    assert a.video_dir is not None and b.video_dir is not None
    per = []
    for f in a.result.frames_written:
        if f not in b.result.frames_written:
            continue
        ia = cv2.imread(str(a.video_dir / FRAME_NAME.format(frame=f)))
        ib = cv2.imread(str(b.video_dir / FRAME_NAME.format(frame=f)))
        ma = cv2.imread(str(a.video_dir / MASK_DIR / MASK_NAME.format(frame=f)), 0)
        mb = cv2.imread(str(b.video_dir / MASK_DIR / MASK_NAME.format(frame=f)), 0)
        d = np.abs(ia.astype(np.int16) - ib.astype(np.int16))
        dm = np.abs(ma.astype(np.int16) - mb.astype(np.int16))
        per.append(
            {
                "frame": f,
                "max_abs": int(d.max()),
                "mean_abs": float(d.mean()),
                "ssim": ssim(ia, ib),
                "mask_max_abs": int(dm.max()),
            }
        )
    return {
        "frames_compared": len(per),
        "same_frame_list": a.result.frames_written == b.result.frames_written,
        "max_abs": max((p["max_abs"] for p in per), default=None),
        "mean_abs": float(np.mean([p["mean_abs"] for p in per])) if per else None,
        "ssim_min": min((p["ssim"] for p in per), default=None),
        "mask_max_abs": max((p["mask_max_abs"] for p in per), default=None),
        "identical": bool(per) and all(p["max_abs"] == 0 and p["mask_max_abs"] == 0 for p in per),
        "per_frame": per,
    }


def _pf(x: float, n: int) -> str:
    return f"{x / n:.2f}" if n else "-"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12, help="output frames per video")
    ap.add_argument("--grid", type=int, default=75, help="blanket grid (paper: 75)")
    ap.add_argument("--variants", type=int, default=GOAL_VARIANTS_K, help="K renders of one track")
    add_profile_options(ap)
    ap.add_argument("--settle", type=int, help="settle frames, at least (default: the paper's 24)")
    ap.add_argument("--settle-max", type=int, help="settle frames, at most (default 72)")
    ap.add_argument("--seed", type=int, default=1, help="the job's seed (variant 0's too)")
    ap.add_argument(
        "--full-size", action="store_true", help=f"a {FULL_W} x {FULL_H} sample (3DPW's size)"
    )
    ap.add_argument("--format-grid", type=int, default=64, help="grid of the format comparison")
    ap.add_argument("--format-frames", type=int, default=500, help="frames of that track")
    add_job_bench_options(ap)
    args = ap.parse_args()
    if args.variants < 1:
        raise SystemExit("--variants must be at least 1")

    console = Console(width=200)
    farm = farm_cmd()
    with work_folder(args.out, "bench_stages_", console) as work:
        size = (FULL_W, FULL_H) if args.full_size else None
        tag = f"-{FULL_W}x{FULL_H}" if args.full_size else ""
        root = args.sample or work / f"sample-{max(8, args.frames)}{tag}"
        ensure_sample(farm, root, max(8, args.frames), work / "logs" / "sample.log", size)

        common = profile_job_args(args, root, work, args.settle_max)
        logs = work / "logs"

        # (a) combined ---------------------------------------------------------------------
        comb_out, split_out, track = work / "combined", work / "split", work / "track.npz"
        for p in (comb_out, split_out):
            shutil.rmtree(p, ignore_errors=True)
        track.unlink(missing_ok=True)
        console.print("combined: farm job --stage all ...")
        wall = run_logged(
            [*farm, "job", *common, "--out", str(comb_out)], logs / "combined.log", "combined"
        )
        combined = video_proc("all", wall, comb_out, VIDEO)
        console.print(f"  {combined.frames} frames, {wall:.1f} s")

        # (b) simulate, then render --------------------------------------------------------
        console.print("split: farm job --stage simulate, then --stage render ...")
        stage = [*farm, "job", *common, "--out", str(split_out), "--track", str(track)]
        wall = run_logged([*stage, "--stage", "simulate"], logs / "simulate.log", "simulate")
        sim = Proc("simulate", wall, work_result(split_out, f"{VIDEO}.sim"))
        console.print(f"  simulate: {sim.frames} frames, {wall:.1f} s")
        renders: list[Proc] = []
        for k in range(args.variants):
            name = VIDEO if k == 0 else f"{VIDEO}_v{k}"
            wall = run_logged(
                [*stage, "--stage", "render", "--variant", str(k)],
                logs / f"render_v{k}.log",
                f"render variant {k}",
            )
            renders.append(video_proc(f"render v{k}", wall, split_out, name))
            console.print(f"  render variant {k}: {renders[-1].frames} frames, {wall:.1f} s")

        # The hand-off, timed apart on the track the simulation wrote.
        tr, _ = read_track(track)
        copy = work / "handoff" / "track.npz"
        write_s = best_of(3, lambda: write_track(copy, tr))
        read_s = best_of(3, lambda: read_track(copy))
        track_bytes = track.stat().st_size

        paths = [
            Route("combined (stage all)", [combined], videos=1),
            Route("split (simulate + render)", [sim, renders[0]], 1, write_s + read_s),
            Route(
                f"{args.variants} variants (1 simulate + {args.variants} renders)",
                [sim, *renders],
                args.variants,
                write_s + args.variants * read_s,
            ),
        ]
        one_video = combined.wall_s
        frames_cmp = compare_frames(renders[0], combined)

        # -- the table: one column per path ------------------------------------------------
        n_sim = max(1, sim.frames)
        size_label = "1080 x 1920" if args.full_size else "sample size"
        console.print(
            f"[bold]Stages[/bold]: {SEQUENCE} subject 0, {size_label},"
            f" seed {args.seed}, grid {args.grid},"
            f" {combined.frames} output frames, profile {args.profile}, device {args.device},"
            f" {os.cpu_count()} CPU cores; worker-seconds = wall-clock of the farm job"
            " processes"
        )
        t = Table(title="one column per path", title_justify="left")
        t.add_column("")
        for p in paths:
            t.add_column(p.name, justify="right")

        def row(name: str, fn: Callable[[Route], str]) -> None:
            t.add_row(name, *(fn(p) for p in paths))

        row("processes", lambda p: str(len(p.procs)))
        row("videos / output frames", lambda p: f"{p.videos} / {p.output_frames}")
        row("worker-seconds", lambda p: f"{p.worker_s:.1f}")
        row("worker-seconds / output frame", lambda p: _pf(p.worker_s, p.output_frames))
        row("vs one combined video", lambda p: f"{p.worker_s / one_video:.2f}x")
        row(
            "  simulate process s",
            lambda p: f"{p.wall_of('simulate'):.1f}" if p.wall_of("simulate") else "-",
        )
        row(
            "  render processes s",
            lambda p: f"{p.wall_of('render'):.1f}" if p.wall_of("render") else "-",
        )
        for key in STAGES:
            row(f"  {key} (result)", lambda p, key=key: f"{p.stage(key):.2f}")
        row(
            "simulate stage s / frame (settle + simulate)",
            lambda p: _pf(p.stage("settle_s") + p.stage("simulate_s"), n_sim),
        )
        row(
            "render stage s / frame (render)",
            lambda p: _pf(p.stage("render_s"), p.output_frames),
        )
        row(
            "hand-off s (track write + reads)",
            lambda p: f"{p.handoff_s:.3f}" if p.handoff_s else "-",
        )
        t.add_row("track file", "-", *[f"{track_bytes / 1e6:.2f} MB"] * 2)
        console.print(t)

        # -- split vs combined frames ------------------------------------------------------
        c = frames_cmp
        verdict = (
            "identical (every pixel of every frame and mask)"
            if c["identical"]
            else f"max |diff| {c['max_abs']}, mean |diff| {c['mean_abs']:.4f},"
            f" SSIM min {c['ssim_min']:.5f}, mask max |diff| {c['mask_max_abs']}"
        )
        console.print(
            f"split variant 0 vs combined, {c['frames_compared']} frames"
            f" (same frame list: {c['same_frame_list']}): {verdict}"
        )

        # -- goals -------------------------------------------------------------------------
        sim_pf_wall = sim.wall_s / n_sim
        ren_pf_wall = renders[0].wall_s / max(1, renders[0].frames)
        sim_pf_t = (sim.result.timings.settle_s + sim.result.timings.simulate_s) / n_sim
        ren_pf_t = renders[0].result.timings.render_s / max(1, renders[0].frames)
        handoff = write_s + read_s
        kpath = paths[2]
        goals = {
            "render <= 1/3 simulate per frame (process wall)": (
                ren_pf_wall / sim_pf_wall,
                ren_pf_wall <= GOAL_RENDER_SHARE * sim_pf_wall,
                f"{ren_pf_wall:.2f} vs {sim_pf_wall:.2f} s/frame",
            ),
            "render <= 1/3 simulate per frame (Blender stage timings)": (
                ren_pf_t / sim_pf_t if sim_pf_t else math.inf,
                ren_pf_t <= GOAL_RENDER_SHARE * sim_pf_t,
                f"render_s {ren_pf_t:.2f} vs settle_s + simulate_s {sim_pf_t:.2f} s/frame",
            ),
            "hand-off <= 5% of the simulate stage": (
                handoff / sim.wall_s,
                handoff <= GOAL_HANDOFF_SHARE * sim.wall_s,
                f"{handoff * 1e3:.1f} ms vs {sim.wall_s:.1f} s simulate process",
            ),
            f"K={args.variants} variants <= 2x one video's worker-seconds": (
                kpath.worker_s / one_video,
                kpath.worker_s <= GOAL_VARIANTS_FACTOR * one_video,
                f"{kpath.worker_s:.1f} vs {one_video:.1f} s",
            ),
        }
        if args.variants != GOAL_VARIANTS_K:
            console.print(
                f"[yellow]note: the variants goal is stated for K = {GOAL_VARIANTS_K};"
                f" this run has K = {args.variants}[/yellow]"
            )
        g = Table(title=f"goals (device {args.device})", title_justify="left")
        for col in ("goal", "ratio", "result", "figures"):
            g.add_column(col, justify="right" if col == "ratio" else "left")
        for name, (ratio, ok, detail) in goals.items():
            g.add_row(name, f"{ratio:.3f}", "PASS" if ok else "fail", detail)
        console.print(g)

        # -- track formats -----------------------------------------------------------------
        fmt_dir = work / "formats"
        fmt_dir.mkdir(exist_ok=True)
        fmt_table, fmt = format_table(args.format_grid, args.format_frames, fmt_dir)
        console.print(fmt_table)

        if args.json:
            figures = {
                "settings": {
                    "sequence": SEQUENCE,
                    "frames": args.frames,
                    "grid": args.grid,
                    "variants": args.variants,
                    "profile": args.profile,
                    "scale": args.scale,
                    "seed": args.seed,
                    "device": args.device,
                    "cpu_count": os.cpu_count(),
                },
                "processes": [
                    {
                        "what": p.what,
                        "wall_s": p.wall_s,
                        "frames": p.result.frames_written,
                        "timings": p.result.timings.model_dump(),
                    }
                    for p in [combined, sim, *renders]
                ],
                "paths": {
                    p.name: {
                        "worker_s": p.worker_s,
                        "videos": p.videos,
                        "output_frames": p.output_frames,
                        "worker_s_per_output_frame": (
                            p.worker_s / p.output_frames if p.output_frames else None
                        ),
                        "vs_one_combined_video": p.worker_s / one_video,
                        "stages_s": {k: p.stage(k) for k in STAGES},
                        "handoff_s": p.handoff_s,
                    }
                    for p in paths
                },
                "handoff": {"write_s": write_s, "read_s": read_s, "track_bytes": track_bytes},
                "split_vs_combined": frames_cmp,
                "goals": {
                    name: {"ratio": ratio, "pass": ok, "detail": detail}
                    for name, (ratio, ok, detail) in goals.items()
                },
                "track_formats": fmt,
            }
            write_figures(args.json, figures, console)


if __name__ == "__main__":
    main()
