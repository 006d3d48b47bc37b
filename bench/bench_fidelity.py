"""Fidelity of the generated dataset: does the blanket stay on and lie like a bed blanket?

Writes the full sample (``--scenes full``: a walking pair seen from the side, a walker
coming towards the camera, a calm subject standing square to the camera and one
standing sideways) long enough for 100+ frame videos, runs it through the local farm
(``farm run``: embedded Redis, real Celery workers, real bpy cloth and Cycles) once per
configuration, and prints one table per configuration (per video: frames, stop
reason, settle frames and residual speed, mean coverage of the subject's silhouette,
share of frames with the head covered, the joints covered in most frames), one
table of totals side by side with the paper's (134,422 frames in 1,275 videos, 66 lost
to cloth failures) and each joint's share of the subjects' labelled frames where it is
occluded, with the number of distinct sets of occluded joints, per configuration (the
export's ``occlusion.per_joint`` and ``occlusion.distinct_sets``).

Configurations: ``paper`` (today's defaults, the paper preset), ``full_body`` (the
full-body preset) and ``previous`` (the literal-reading defaults: the ray reading of
the axes, the bed behind the first frame only, friction 80, the blanket centred on the
torso, exactly 24 settle frames, no coverage stop, no holdout of other people). The
cloth is the paper's (75 x 75, 15 quality and 10 collision steps, 0.5 mm); rendering
uses the fast profile at ``--scale`` (the paper's Cycles budget does not change the
cloth). All configurations share one sample and run one after the other.

    .venv/bin/python bench/bench_fidelity.py [--frames 120] [--limit 0] [--workers 2]
        [--configs paper,previous,full_body,varied] [--scenes full|full_bed] [--grid 75]
        [--keep DIR]

``varied`` is the varied preset (a blanket and a fabric drawn per video); ``--scenes
full_bed`` adds the in-bed patient (``farm sample --scenes full_bed``). A table per
configuration and fabric gives how often the settle cap was hit and the residual speed
at the first frame.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from farm.cli.farm_commands import build_run_settings
from farm.contract import BlanketPlacement, JobResult, SceneSettings
from farm.dataset.smpl_layout import JOINT_NAMES
from farm.export.occlusion_stats import JointOcclusion
from farm.labels.labels_file import read_labels
from farm.local.run import run_local
from farm.sample import write_sample
from farm.scheduler.connection import connect

#: The paper's own totals (BlanketGen, section Results).
PAPER_VIDEOS, PAPER_FRAMES, PAPER_CLOTH_FAILURES = 1275, 134_422, 66
HEAD = JOINT_NAMES.index("head")


def previous_defaults() -> SceneSettings:
    """The literal-reading scene defaults, for comparison (bed fix included: it is not a
    setting)."""
    base = SceneSettings()
    return base.model_copy(
        update={
            "bed_axes": "camera_ray",
            "bed_clearance": "first_frame",
            "bed_centre": "farthest_vertex",
            "blanket": BlanketPlacement(width_m=1.4, length_m=1.1, center_up=0.2),
            "cloth": base.cloth.model_copy(
                update={
                    "body_friction": 80.0,
                    "bending_stiffness": 0.5,
                    "settle_max_frames": 24,
                }
            ),
            "min_coverage": 0.0,
            "other_subjects": "none",
        }
    )


CONFIGS = {
    "paper": lambda: SceneSettings.preset("paper"),
    "full_body": lambda: SceneSettings.preset("full_body"),
    "varied": lambda: SceneSettings.preset("varied"),
    "previous": previous_defaults,
}
#: ``farm sample --scenes`` choices the bench can run on.
SCENES = ("full", "full_bed")


@dataclass
class VideoRow:
    video: str
    frames: int
    stop: str
    failure: str | None
    settle: int
    residual: float | None
    coverage: float | None  # mean silhouette coverage of the subject
    head: float | None  # share of frames with the head joint covered
    joints: str  # joints covered in at least half of the frames
    fabric: str = "paper"  # the cloth's fabric (varied: the one drawn)
    at_rest: bool | None = None  # settled before the cap
    arms_on_top: int = 0  # varied: arms lying on top of the blanket (0-2)


def _rows(farm_out: Path, run: str, occlusion: JointOcclusion | None = None) -> list[VideoRow]:
    """Per-video rows; ``occlusion`` is given every subject's labelled frames (the
    export's blanket annotations, as its ``stats.json`` counts them)."""
    conn = connect(farm_out=farm_out, holder="bench_fidelity")
    try:
        ledger = conn.ledger
        jobs = ledger.jobs(list(ledger.iter_jobs(run)))
    finally:
        conn.close()
    rows = []
    for j in sorted(jobs, key=lambda j: j.video):
        if j.excluded or j.result_json is None:
            rows.append(
                VideoRow(j.video, 0, j.state.value, j.failure_class, 0, None, None, None, "")
            )
            continue
        r = JobResult.model_validate_json(j.result_json)
        cov = head = None
        joints = ""
        labels = (
            read_labels(Path(j.output)) if r.frames_written and Path(j.output).is_dir() else None
        )
        s = labels.subject(j.subject) if labels else None
        if s is not None and s.labelled.any():
            ok = s.labelled
            cov = float(np.nanmean(s.coverage[ok]))
            occ = s.smpl_occluded[ok]
            if occlusion is not None:
                occlusion.add(JointOcclusion.from_bits(occ))
            head = float(occ[:, HEAD].mean())
            joints = ", ".join(JOINT_NAMES[i] for i in np.flatnonzero(occ.mean(0) >= 0.5))
        rows.append(
            VideoRow(
                video=j.video,
                frames=len(r.frames_written),
                stop=r.stop_reason.value,
                failure=r.failure_class.value if r.failure_class else None,
                settle=r.settle_frames,
                residual=r.settle_residual_m_s,
                coverage=cov,
                head=head,
                joints=joints,
                fabric=r.blanket_draw.fabric if r.blanket_draw else "paper",
                at_rest=r.settle_at_rest,
                arms_on_top=len(r.blanket_draw.limbs_over) if r.blanket_draw else 0,
            )
        )
    return rows


def _fmt(x: float | None, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def _video_table(name: str, rows: list[VideoRow]) -> Table:
    t = Table(title=f"{name}: per video", title_justify="left")
    for col in ("video", "frames", "stop reason", "settle", "residual m/s", "coverage",
                "head covered", "joints covered in >= half the frames"):  # fmt: skip
        t.add_column(col, justify="right" if col in ("frames", "settle") else "left")
    for r in rows:
        stop = r.stop + (f" ({r.failure})" if r.failure else "")
        t.add_row(
            r.video, str(r.frames), stop, str(r.settle), _fmt(r.residual, ".3f"),
            _fmt(r.coverage, ".0%"), _fmt(r.head, ".0%"), r.joints or "-",
        )  # fmt: skip
    return t


def _totals(rows: list[VideoRow]) -> dict[str, str]:
    n = len(rows)
    frames = [r.frames for r in rows]
    share = lambda pred: f"{sum(1 for r in rows if pred(r)) / max(1, n):.0%}"  # noqa: E731
    heads = [r.head for r in rows if r.head is not None]
    covs = [r.coverage for r in rows if r.coverage is not None]
    return {
        "videos": str(n),
        "frames": str(sum(frames)),
        "frames per video (mean)": f"{statistics.mean(frames):.1f}" if frames else "-",
        "frames per video (median)": f"{statistics.median(frames):.0f}" if frames else "-",
        "fell off": share(lambda r: r.stop == "blanket_fell_off"),
        "low coverage": share(lambda r: r.stop == "low_coverage"),
        "cloth failures": share(lambda r: r.stop == "simulation_unstable"),
        "blow-ups while settling": str(
            sum(1 for r in rows if r.stop == "simulation_unstable" and r.frames == 0)
        ),
        "mean coverage": f"{statistics.mean(covs):.0%}" if covs else "-",
        "videos with the head covered (> 10% of frames)": (
            f"{sum(1 for h in heads if h > 0.1)} of {len(heads)}"
        ),
    }


def _settle_table(rows: dict[str, list[VideoRow]]) -> Table:
    """Per configuration and fabric: how often the settle cap ended settling, and the
    residual speed (the fastest cloth vertex) at the first output frame; and of the
    videos with an arm laid on top of the blanket, how many and how many capped."""
    t = Table(title="settling per fabric", title_justify="left")
    for col in ("config", "fabric", "videos", "cap hit", "settle frames (median)",
                "residual m/s (median)", "residual m/s (max)",
                "arm on top: videos (cap hit)"):  # fmt: skip
        t.add_column(col, justify="left" if col in ("config", "fabric") else "right")
    for name, config_rows in rows.items():
        for fabric in sorted({r.fabric for r in config_rows}):
            rs = [r for r in config_rows if r.fabric == fabric and r.residual is not None]
            if not rs:
                continue
            capped = sum(1 for r in rs if r.at_rest is False)
            res = [r.residual for r in rs if r.residual is not None]
            arms = [r for r in rs if r.arms_on_top]
            t.add_row(
                name, fabric, str(len(rs)), f"{capped} ({capped / len(rs):.0%})",
                f"{statistics.median(r.settle for r in rs):.0f}",
                f"{statistics.median(res):.3f}", f"{max(res):.3f}",
                f"{len(arms)} ({sum(1 for r in arms if r.at_rest is False)})",
            )  # fmt: skip
    return t


def _occlusion_table(occlusion: dict[str, JointOcclusion]) -> Table:
    """Each joint's share of blanket annotations where it is occluded, per
    configuration (``stats.json``'s ``occlusion.per_joint``), and the distinct sets."""
    t = Table(title="occluded joints, share of blanket annotations", title_justify="left")
    t.add_column("joint")
    for name in occlusion:
        t.add_column(name, justify="right")
    shares = {name: o.shares() for name, o in occlusion.items()}
    for joint in JOINT_NAMES:
        t.add_row(joint, *(_fmt(shares[n][joint], ".0%") for n in occlusion))
    t.add_row("annotations", *(str(o.annotations) for o in occlusion.values()))
    t.add_row("distinct sets", *(str(len(o.sets)) for o in occlusion.values()))
    return t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=120, help="frames per sample sequence")
    ap.add_argument("--limit", type=int, default=0, help="at most N frames per video (0: no limit)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--grid", type=int, default=75, help="blanket grid (paper: 75)")
    ap.add_argument("--scale", type=float, default=0.5, help="render resolution scale")
    ap.add_argument("--samples", type=int, default=16, help="Cycles samples per pixel")
    ap.add_argument("--configs", default="paper,previous,full_body")
    ap.add_argument(
        "--scenes",
        default="full",
        choices=SCENES,
        help="the sample's scenes (farm sample --scenes): full_bed adds the in-bed patient",
    )
    ap.add_argument(
        "--keep",
        type=Path,
        help="work in this folder and keep it (a second run reuses its sample and resumes"
        " its farm runs, so configurations already run cost nothing)",
    )
    args = ap.parse_args()
    names = [c for c in args.configs.split(",") if c]
    for c in names:
        if c not in CONFIGS:
            raise SystemExit(f"unknown configuration {c!r}; expected some of {list(CONFIGS)}")

    work = args.keep or Path(tempfile.mkdtemp(prefix="bench_fidelity_"))
    work.mkdir(parents=True, exist_ok=True)
    console = Console(width=200)
    totals: dict[str, dict[str, str]] = {}
    occlusion: dict[str, JointOcclusion] = {}
    all_rows: dict[str, list[VideoRow]] = {}
    try:
        t0 = time.perf_counter()
        root = work / "sample"
        if not (root / "3DPW" / "sequenceFiles").is_dir():  # --keep DIR reuses its sample
            write_sample(root, n_frames=args.frames, scenes=args.scenes)
        dataset_root, smpl_dir = root / "3DPW", root / "smpl"
        console.print(f"sample: {root}, {time.perf_counter() - t0:.0f} s")
        for name in names:
            out = work / f"farm-{name}"
            rs = build_run_settings(
                name=name.replace("_", "-"),
                dataset_root=dataset_root,
                smpl_dir=smpl_dir,
                output_root=out,
                profile="fast",
                grid=args.grid,
                scale=args.scale,
                samples=args.samples,
                frames=args.limit or None,
            )
            grid = rs.scene.cloth.grid
            scene = CONFIGS[name]()
            rs = rs.model_copy(
                update={"scene": scene.model_copy(
                    update={"cloth": scene.cloth.model_copy(update={"grid": grid})}
                )}
            )  # fmt: skip
            t0 = time.perf_counter()
            report = run_local(rs, workers=args.workers, console=console, show_progress=False)
            elapsed = time.perf_counter() - t0
            occlusion[name] = JointOcclusion()
            rows = _rows(out, rs.name, occlusion[name])
            all_rows[name] = rows
            console.print(_video_table(f"{name} ({elapsed:.0f} s)", rows))
            totals[name] = _totals(rows)
            totals[name]["distinct sets of occluded joints"] = str(len(occlusion[name].sets))
            (work / f"{name}.json").write_text(
                json.dumps([r.__dict__ for r in rows], indent=1, default=str)
            )
            if report.interrupted:
                break
        t = Table(title="totals, side by side with the paper", title_justify="left")
        t.add_column("")
        for name in totals:
            t.add_column(name, justify="right")
        t.add_column("BlanketGen paper", justify="right")
        paper = {
            "videos": str(PAPER_VIDEOS),
            "frames": str(PAPER_FRAMES),
            "frames per video (mean)": f"{PAPER_FRAMES / PAPER_VIDEOS:.1f}",
            "cloth failures": f"{PAPER_CLOTH_FAILURES / PAPER_VIDEOS:.1%}",
        }
        for key in next(iter(totals.values()), {}):
            t.add_row(key, *(totals[n][key] for n in totals), paper.get(key, "-"))
        console.print(t)
        console.print(_settle_table(all_rows))
        console.print(_occlusion_table(occlusion))
        console.print(
            f"contact sheets: {work}/farm-<config>/<split>/<sequence>/<video>/preview.jpg"
        )
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
