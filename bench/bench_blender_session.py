"""Worker-seconds per render job: a fresh Blender process each, or one Blender session.

One render-stage job of the generated sample (variant 0 of a cloth track: ``farm
sample``, ``farm job --stage simulate``, then ``farm job --stage render`` once, whose
spec is the template) is run N times each way, as a render worker runs it:

- ``fresh``: :func:`farm.worker.supervise.run_blender`, ``python -m blender_jobs JOB.json``
  per job (what every worker does by default);
- ``session``: :meth:`farm.worker.blender_session.BlenderSession.run`, one session for
  all N jobs (``farm worker --blender-session``); its first job starts it.

The two are interleaved (fresh 1, session 1, session 2, fresh 2, ...) so that a change
of load on a shared machine hits both alike, after one untimed fresh job (disk cache).
Per job:

- ``wall``: from hand-over to result, what the worker waits (compositing, the same
  either way, is left out);
- ``job``: the job's own time as Blender timed it (``prepare_s + total_s`` of its
  result: inputs, scene, renders);
- ``start``: wall less job: Python's start, the imports (``bpy``, numpy, OpenCV, the
  farm), the spec and result files and the exit, for a fresh process; the reset
  (factory settings) and the line round trip, for a session job;
- ``prepare_s``: the job's inputs (read from the track's body cache); in a fresh
  process it also holds the imports the job makes lazily there (numpy, OpenCV,
  ``farm.scene``), which a session made once;
- ``CPU``: user + system seconds of the Blender process (fresh: the reaped child's
  rusage; session: ``/proc/PID/stat`` before and after);
- ``/ frame``: wall per output frame.

Every render PNG of session job k is compared with fresh job k's: identical, or SSIM
with the largest difference (and the fresh jobs among themselves, to tell Cycles'
own noise from the session's doing).

    .venv/bin/python bench/bench_blender_session.py [--jobs 6] [--frames 4] [--grid 30]
        [--profile fast] [--scale S] [--device cpu] [--out DIR] [--json PATH]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from farm_jobs import (
    VIDEO,
    add_job_bench_options,
    add_profile_options,
    ensure_sample,
    farm_cmd,
    profile_job_args,
    run_logged,
    ssim,
    work_folder,
    write_figures,
)
from rich.console import Console
from rich.table import Table

from farm.contract import SPEC_FILE, JobResult, JobSpec
from farm.worker.blender_call import BlenderCall
from farm.worker.blender_session import BlenderSession
from farm.worker.supervise import run_blender

_TICK = os.sysconf("SC_CLK_TCK")
#: Frames per sequence of the sample the bench writes (as tests/conftest.py's).
SAMPLE_FRAMES = 40


@dataclass
class Run:
    """One job, one way."""

    wall_s: float
    cpu_s: float
    result: JobResult
    folder: Path

    @property
    def job_s(self) -> float:
        return self.result.timings.prepare_s + self.result.timings.total_s

    @property
    def start_s(self) -> float:
        return self.wall_s - self.job_s

    @property
    def frames(self) -> int:
        return len(self.result.frames_written)


def run_figures(r: Run) -> dict:
    return {
        "wall_s": r.wall_s,
        "start_s": r.start_s,
        "cpu_s": r.cpu_s,
        "timings": r.result.timings.model_dump(),
    }


def children_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def proc_cpu(pid: int | None) -> float:
    """User + system seconds of a live process (all its threads); 0 if none."""
    if pid is None:
        return 0.0
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / _TICK  # utime, stime (fields 14, 15)


def fresh_run(spec: JobSpec) -> Run:
    c0, t0 = children_cpu(), time.perf_counter()
    result = run_blender(spec, BlenderCall(log_path=spec.output_dir.with_suffix(".log")))
    wall = time.perf_counter() - t0
    return Run(wall, children_cpu() - c0, result, spec.output_dir)


def session_run(session: BlenderSession, spec: JobSpec) -> Run:
    before_pid = session.pid
    c0, t0 = proc_cpu(before_pid), time.perf_counter()
    result = session.run(spec, BlenderCall(log_path=spec.output_dir.with_suffix(".log")))
    wall = time.perf_counter() - t0
    pid = session.pid
    cpu = proc_cpu(pid) - (c0 if pid == before_pid else 0.0)
    return Run(wall, cpu, result, spec.output_dir)


def compare(a: Run, b: Run) -> dict:
    """Every PNG Blender wrote for ``a`` against ``b``'s of the same name."""
    per = []
    for pa in sorted(a.folder.glob("*.png")):
        pb = b.folder / pa.name
        ia = cv2.imread(str(pa), cv2.IMREAD_UNCHANGED)
        ib = cv2.imread(str(pb), cv2.IMREAD_UNCHANGED)
        if ib is None or ia.shape != ib.shape:
            per.append({"file": pa.name, "missing_or_resized": True})
            continue
        d = np.abs(ia.astype(np.int16) - ib.astype(np.int16))
        per.append(
            {
                "file": pa.name,
                "max_abs": int(d.max()),
                "ssim": 1.0 if not d.any() else ssim(ia, ib),
            }
        )
    broken = [p for p in per if p.get("missing_or_resized")]
    return {
        "files": len(per),
        "identical": bool(per) and not broken and all(p["max_abs"] == 0 for p in per),
        "max_abs": max((p.get("max_abs", 255) for p in per), default=None),
        "ssim_min": min((p.get("ssim", 0.0) for p in per), default=None),
        "broken": [p["file"] for p in broken],
        "per_file": per,
    }


def verdict(c: dict) -> str:
    if c["identical"]:
        return f"identical ({c['files']} PNGs)"
    if c["broken"]:
        return f"missing or resized: {', '.join(c['broken'])}"
    ok = "SSIM >= 0.999" if c["ssim_min"] >= 0.999 else "SSIM BELOW 0.999"
    return f"{ok}: min {c['ssim_min']:.5f}, max |diff| {c['max_abs']} ({c['files']} PNGs)"


def render_spec(work: Path, farm: list[str], common: list[str]) -> JobSpec:
    """The template: simulate the track, render it once with ``farm job``, take its spec."""
    out = work / "track"
    logs = work / "logs"
    run_logged([*farm, "job", *common, "--out", str(out), "--stage", "simulate"],
               logs / "simulate.log", "farm job --stage simulate")  # fmt: skip
    run_logged([*farm, "job", *common, "--out", str(out), "--stage", "render"],
               logs / "render.log", "farm job --stage render")  # fmt: skip
    (folder,) = [p for p in (out / ".work").iterdir() if p.name.rsplit(".", 1)[0] == VIDEO]
    return JobSpec.model_validate_json((folder / SPEC_FILE).read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=6, help="jobs each way (N)")
    ap.add_argument("--frames", type=int, default=4, help="output frames per job")
    ap.add_argument("--grid", type=int, default=30, help="blanket grid (paper: 75)")
    add_profile_options(ap)
    ap.add_argument("--settle", type=int, default=6, help="settle frames of the simulation")
    ap.add_argument("--seed", type=int, default=1)
    add_job_bench_options(ap)
    args = ap.parse_args()
    if args.jobs < 2:
        raise SystemExit("--jobs must be at least 2 (a session's first job starts it)")

    console = Console(width=160)
    farm = farm_cmd()
    with work_folder(args.out, "bench_blender_session_", console) as work:
        # The tests' sample length: the pair sequence's invalid stretch is mid-way, not
        # within the first frames (a sample of 8 frames stops the video at frame 3).
        n = max(SAMPLE_FRAMES, args.frames)
        root = args.sample or work / f"sample-{n}"
        ensure_sample(farm, root, n, work / "logs" / "sample.log")
        common = profile_job_args(args, root, work, args.settle)
        console.print("the render job: farm job --stage simulate, then --stage render ...")
        template = render_spec(work, farm, common)

        def spec(name: str) -> JobSpec:
            return template.model_copy(update={"output_dir": work / "jobs" / name})

        console.print("untimed warm-up job (fresh process) ...")
        fresh_run(spec("warm-up"))
        fresh: list[Run] = []
        sess: list[Run] = []
        session = BlenderSession()
        pids = []
        try:
            for k in range(1, args.jobs + 1):
                for way in ("fresh", "session") if k % 2 else ("session", "fresh"):
                    if way == "fresh":
                        fresh.append(fresh_run(spec(f"fresh-{k}")))
                    else:
                        sess.append(session_run(session, spec(f"session-{k}")))
                pids.append(session.pid)
                for r in (fresh[-1], sess[-1]):
                    if not r.result.ok:
                        raise SystemExit(f"job {k} failed: {r.result.message}")
                console.print(
                    f"  job {k}: fresh {fresh[-1].wall_s:.2f} s, session {sess[-1].wall_s:.2f} s"
                )
        finally:
            session.close()
        checks = [compare(f, s) for f, s in zip(fresh, sess, strict=True)]
        among_fresh = [compare(fresh[0], f) for f in fresh[1:]]

        # -- per job ---------------------------------------------------------------------
        n_frames = fresh[0].frames
        console.print(
            f"[bold]Blender session[/bold]: {VIDEO} (render stage, variant 0), grid"
            f" {args.grid}, {n_frames} output frames, profile {args.profile}"
            f"{'' if args.scale is None else f' at scale {args.scale}'}, device"
            f" {args.device}, {os.cpu_count()} CPU cores; {args.jobs} jobs each way,"
            f" interleaved; one session, pid {pids[0]}"
            f"{'' if len(set(pids)) == 1 else f' (then {sorted(set(pids) - {pids[0]})})'}"
        )
        t = Table(title="per job (seconds)", title_justify="left")
        for col in ("job", "fresh wall", "fresh start", "session wall", "session start",
                    "saved", "session frames vs fresh"):  # fmt: skip
            t.add_column(col, justify="left" if col.startswith("session frames") else "right")
        for k, (f, s, c) in enumerate(zip(fresh, sess, checks, strict=True), 1):
            t.add_row(str(k), f"{f.wall_s:.2f}", f"{f.start_s:.2f}", f"{s.wall_s:.2f}",
                      f"{s.start_s:.2f}", f"{f.wall_s - s.wall_s:+.2f}", verdict(c))  # fmt: skip
        console.print(t)

        # -- side by side ------------------------------------------------------------------
        def mean(runs: list[Run], key: Callable[[Run], float]) -> float:
            return statistics.fmean(key(r) for r in runs)

        rows: list[tuple[str, Callable[[Run], float], list[int] | None]] = [
            ("worker-seconds / job (wall), all jobs", lambda r: r.wall_s, None),
            ("  median", lambda r: r.wall_s, None),
            ("  job 1 (a session's first starts it)", lambda r: r.wall_s, [0]),
            (f"  jobs 2..{args.jobs}", lambda r: r.wall_s, list(range(1, args.jobs))),
            ("start + imports / job (wall - job)", lambda r: r.start_s, None),
            (f"  jobs 2..{args.jobs}", lambda r: r.start_s, list(range(1, args.jobs))),
            ("job itself (prepare_s + total_s)", lambda r: r.job_s, None),
            ("  prepare_s (fresh: + lazy imports)", lambda r: r.result.timings.prepare_s, None),
            ("  scene_s", lambda r: r.result.timings.scene_s, None),
            ("  render_s", lambda r: r.result.timings.render_s, None),
            ("CPU s / job (Blender process)", lambda r: r.cpu_s, None),
            ("worker-seconds / output frame", lambda r: r.wall_s / max(1, r.frames), None),
            (f"  jobs 2..{args.jobs}", lambda r: r.wall_s / max(1, r.frames),
             list(range(1, args.jobs))),
        ]  # fmt: skip
        s = Table(title="side by side (seconds, means unless said)", title_justify="left")
        for col in ("", "fresh process", "session", "session - fresh", "session / fresh"):
            s.add_column(col, justify="left" if not col else "right")
        figures_rows = {}
        for name, key, idx in rows:
            fr = fresh if idx is None else [fresh[i] for i in idx]
            se = sess if idx is None else [sess[i] for i in idx]
            if name.strip() == "median":
                a = statistics.median(key(r) for r in fr)
                b = statistics.median(key(r) for r in se)
            else:
                a, b = mean(fr, key), mean(se, key)
            s.add_row(name, f"{a:.3f}", f"{b:.3f}", f"{b - a:+.3f}", f"{b / a:.2f}x" if a else "-")
            figures_rows[name.strip()] = {"fresh": a, "session": b}
        console.print(s)
        same = all(c["identical"] for c in checks)
        near = all(not c["broken"] and c["ssim_min"] >= 0.999 for c in checks)
        fresh_same = all(c["identical"] for c in among_fresh)
        console.print(
            "frames: session job k vs fresh job k: "
            + (
                "identical, every PNG of every job"
                if same
                else ("all SSIM >= 0.999" if near else "[red]DIFFER[/red]")
                + f"; the fresh jobs among themselves: {verdict(among_fresh[0])}"
                + (" (Cycles' own run-to-run noise)" if not fresh_same else "")
            )
        )
        rest = list(range(1, args.jobs))
        faster = mean([sess[i] for i in rest], lambda r: r.wall_s) < mean(
            [fresh[i] for i in rest], lambda r: r.wall_s
        )
        console.print(
            "result: the session is "
            + ("[green]faster[/green]" if faster else "[red]NOT faster[/red]")
            + f" per job after its first (jobs 2..{args.jobs}, mean wall)"
        )
        if args.json:
            write_figures(
                args.json,
                {
                    "settings": {
                        k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()
                    },
                    "cpu_count": os.cpu_count(),
                    "session_pids": pids,
                    "summary": figures_rows,
                    "jobs": [
                        {
                            "k": k,
                            "fresh": run_figures(f),
                            "session": run_figures(x),
                            "frames": c,
                        }
                        for k, (f, x, c) in enumerate(zip(fresh, sess, checks, strict=True), 1)
                    ],
                    "fresh_among_themselves": among_fresh,
                    "session_faster": faster,
                },
                console,
            )


if __name__ == "__main__":
    main()
