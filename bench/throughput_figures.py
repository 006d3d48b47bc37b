"""The arithmetic of ``bench/bench_throughput.py``, apart from its runs (tests cover it).

Not a bench itself: ``bench/bench_throughput.py`` imports it as a sibling.

- :func:`run_tree_cpu`: a command's CPU seconds with every process it starts,
  reaped ones included (the kernel adds a waited-for child's usage to its parent's
  ``RUSAGE_CHILDREN``; with this process a child subreaper, orphans come back to it
  and are reaped too, so nothing of the run's tree is lost);
- :func:`stage_cpu`: one video's CPU seconds by stage from its ``meta.json`` timings;
- :func:`split_run`: a run's total CPU over its videos' stages, the rest the farm's;
- :func:`projected_hours`: a dataset's hours on a box of cores at a CPU cost per frame.
"""

from __future__ import annotations

import ctypes
import errno
import os
import resource
import subprocess
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

#: BlanketGen-3DPW's frames (the paper's dataset).
DATASET_FRAMES = 134_422
#: The box the projection assumes.
PROJECTION_CORES = 64
#: Output frames per video in the paper's dataset (134,422 frames over its videos, about
#: 105 each): where the per-video costs (start, scene, settle) are spread thinner.
PAPER_FRAMES_PER_VIDEO = 105

#: The table's stages, in order: (label, how many per video or per frame).
STAGES = (
    "prepare",
    "scene",
    "settle",
    "simulate",
    "render",
    "composite",
    "labels",
    "blender_start",
    "farm_overhead",
)
#: Cycles' phases of the render stage (``blender_jobs/render_phases.py``), each a
#: ``render_<phase>_cpu_s`` entry of a video's timings.
RENDER_PHASES = ("sync", "bvh", "path_trace", "denoise", "write")
#: Stages paid once per video whatever its length (the rest grow with its frames).
PER_VIDEO_STAGES = frozenset({"prepare", "scene", "settle", "blender_start"})

_PR_SET_CHILD_SUBREAPER = 36


def become_subreaper() -> bool:
    """Make this process the child subreaper of its descendants (Linux): an orphan of
    the run (a daemon whose parent exited first) is re-parented here, not to init, so
    :func:`run_tree_cpu` can reap it and count its CPU. False where it is not possible."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def reap_orphans(deadline_s: float) -> int:
    """Wait for every child left (orphans re-parented here), at most ``deadline_s``
    seconds; how many were reaped."""
    n, end = 0, time.monotonic() + deadline_s
    while True:
        try:
            pid, _ = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return n
        except OSError as exc:  # pragma: no cover - EINTR and the like
            if exc.errno == errno.EINTR:
                continue
            raise
        if pid:
            n += 1
            continue
        if time.monotonic() > end:
            return n
        time.sleep(0.1)


@dataclass(frozen=True)
class TreeRun:
    rc: int
    cpu_s: float  # user + system seconds of the command and every descendant
    wall_s: float
    orphans: int  # descendants reaped here after the command itself exited


def run_tree_cpu(cmd: Sequence[str], log: Path, env: Mapping[str, str] | None = None) -> TreeRun:
    """Run ``cmd`` (output to ``log``) and measure the CPU of its whole process tree."""
    become_subreaper()
    reap_orphans(0)  # nothing of an earlier run counted now
    before = _children_cpu()
    t0 = time.perf_counter()
    with log.open("w") as fh:
        rc = subprocess.run(list(cmd), stdout=fh, stderr=subprocess.STDOUT, env=env).returncode
    orphans = reap_orphans(30.0)
    return TreeRun(rc, _children_cpu() - before, time.perf_counter() - t0, orphans)


def stage_cpu(timings: Mapping[str, float]) -> dict[str, float]:
    """One video's CPU seconds by stage (:data:`STAGES` less the farm's overhead) from
    its ``meta.json`` timings (``StageTimings``): Blender's stages, the worker's
    compositing and labels, and Blender's start and imports (its process CPU less its
    stages)."""
    t = {k: float(v or 0.0) for k, v in timings.items()}
    out = {
        "prepare": t.get("prepare_cpu_s", 0.0),
        "scene": t.get("scene_cpu_s", 0.0),
        "settle": t.get("settle_cpu_s", 0.0),
        "simulate": t.get("simulate_cpu_s", 0.0),
        "render": t.get("render_cpu_s", 0.0),
        "composite": t.get("composite_cpu_s", 0.0),
        "labels": t.get("labels_cpu_s", 0.0),
    }
    in_blender = sum(out[k] for k in ("prepare", "scene", "settle", "simulate", "render"))
    out["blender_start"] = max(0.0, t.get("process_cpu_s", 0.0) - in_blender)
    return out


@dataclass(frozen=True)
class RunSplit:
    videos: int
    frames: int
    total_cpu_s: float
    stages: dict[str, float]  # CPU seconds of the run by stage (farm_overhead the rest)
    #: The render stage's CPU seconds by Cycles' phase (:data:`RENDER_PHASES`).
    render_phases: dict[str, float] = field(default_factory=dict)

    @property
    def per_frame(self) -> float:
        return self.total_cpu_s / self.frames if self.frames else float("nan")

    def stage_per_frame(self, stage: str) -> float:
        return self.stages[stage] / self.frames if self.frames else float("nan")

    def phase_per_frame(self, phase: str) -> float:
        cpu = self.render_phases.get(phase, float("nan"))
        return cpu / self.frames if self.frames else float("nan")

    def phase_share(self, phase: str) -> float:
        """The phase's share of the render stage."""
        render = self.stages["render"]
        return self.render_phases.get(phase, float("nan")) / render if render else float("nan")

    def share(self, stage: str) -> float:
        return self.stages[stage] / self.total_cpu_s if self.total_cpu_s else float("nan")

    def per_frame_at(self, frames_per_video: int) -> float:
        """CPU seconds per output frame were every video ``frames_per_video`` frames
        long: the per-frame stages as measured, the per-video ones (and the farm's
        overhead, counted per video: conservative) spread over that many frames."""
        if not self.frames or not self.videos:
            return float("nan")
        fixed = sum(v for k, v in self.stages.items() if k in PER_VIDEO_STAGES)
        fixed += self.stages["farm_overhead"]
        per_frame = (self.total_cpu_s - fixed) / self.frames
        return per_frame + fixed / self.videos / frames_per_video


def split_run(total_cpu_s: float, videos: Iterable[tuple[int, Mapping[str, float]]]) -> RunSplit:
    """A run's CPU by stage: each video's (frames, timings) summed, the farm's overhead
    the measured total less them (negative would mean the total missed a process)."""
    stages = dict.fromkeys(STAGES, 0.0)
    phases = dict.fromkeys(RENDER_PHASES, 0.0)
    n_videos = n_frames = 0
    for frames, timings in videos:
        n_videos += 1
        n_frames += frames
        for k, v in stage_cpu(timings).items():
            stages[k] += v
        for phase in RENDER_PHASES:
            phases[phase] += float(timings.get(f"render_{phase}_cpu_s") or 0.0)
    stages["farm_overhead"] = total_cpu_s - sum(stages.values())
    return RunSplit(n_videos, n_frames, total_cpu_s, stages, phases)


def projected_hours(
    cpu_s_per_frame: float, frames: int = DATASET_FRAMES, cores: int = PROJECTION_CORES
) -> float:
    """Wall hours for ``frames`` frames at ``cpu_s_per_frame`` on ``cores`` busy cores."""
    return cpu_s_per_frame * frames / cores / 3600.0


def first_videos(subjects: Mapping[str, int], limit: int) -> list[str]:
    """Sequences (``--sequence`` of ``farm run``) for at least ``limit`` videos, one per
    subject: the fewest subjects first, then by name, so a small limit is met exactly
    where it can be."""
    order = sorted(subjects, key=lambda s: (subjects[s], s))
    chosen: list[str] = []
    n = 0
    for seq in order:
        if n >= limit:
            break
        chosen.append(seq)
        n += subjects[seq]
    return chosen
