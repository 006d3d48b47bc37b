"""What a running job has done so far and how it reports it: the tally its result is
made from, its progress lines, and the safe points where a SIGTERM stops it.
"""

from __future__ import annotations

import json
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import bpy
import numpy as np

import farm
from farm.contract import (
    PROGRESS_PREFIX,
    FailureClass,
    JobResult,
    JobSpec,
    StageTimings,
    StopReason,
)
from farm.scene.scene_plan import ScenePlan

Emit = Callable[[dict[str, Any]], None]
#: Returns the name of the signal that asked the job to stop, or None.
StopRequested = Callable[[str], str | None]


class Terminated(Exception):
    """The process was asked to stop (SIGTERM: cancelled, or out of time)."""


def emit_progress(event: dict[str, Any]) -> None:
    """One machine-readable progress line on stdout (parsed by farm.worker.execute)."""
    sys.stdout.write(PROGRESS_PREFIX + json.dumps(event, separators=(",", ":")) + "\n")
    sys.stdout.flush()


def versions(device: str) -> dict[str, str]:
    """What made the renders (recorded in the result, so renders stay comparable)."""
    return {
        "blanketgen-farm": farm.__version__,
        "blender": bpy.app.version_string,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "render_device": device,
    }


def check_stop(stop: StopRequested, where: str) -> None:
    """Raise :class:`Terminated` if a signal asked the job to stop (a safe point)."""
    sig = stop("signal")
    if sig:
        raise Terminated(f"terminated by {sig} {where}")


@dataclass
class JobTally:
    """What the job has done so far: the numbers its :class:`JobResult` reports.

    One object the three stages update in turn, so a stop at any point (fall-off,
    blow-up, invalid pose, low coverage, the end) reports everything up to there.
    """

    spec: JobSpec
    plan: ScenePlan
    t_start: float
    device: str = "unset"
    timings: dict[str, float] = field(
        default_factory=lambda: {k: 0.0 for k in StageTimings.model_fields}
    )
    written: list[int] = field(default_factory=list)  # source frames rendered
    distances: list[float] = field(default_factory=list)  # per written frame
    coverages: list[float] = field(default_factory=list)  # per written frame
    settle_used: int = 0
    residual: float | None = None
    #: Whether settling ended at rest (a render stage reads it from its track; None: a
    #: track that does not say).
    at_rest: bool | None = None
    #: The blanket's world vertices of each written frame (kept by a simulate job only).
    cloth: list[np.ndarray] = field(default_factory=list)

    def result(
        self,
        reason: StopReason,
        stop_frame: int | None,
        message: str,
        failure: FailureClass | None = None,
    ) -> JobResult:
        """The job's result, stopped now for ``reason`` before source frame ``stop_frame``."""
        timings = self.timings
        n = max(1, len(self.written))
        timings["total_s"] = time.perf_counter() - self.t_start
        return JobResult(
            spec_digest=self.spec.digest(),
            video=self.spec.video_name,
            frames_written=self.written,
            stop_frame=stop_frame,
            stop_reason=reason,
            failure_class=failure,
            message=message,
            timings=StageTimings(**timings),
            per_frame_simulate_s=timings["simulate_s"] / n,
            per_frame_render_s=timings["render_s"] / n,
            blanket_color=self.plan.color,
            versions=versions(self.device),
            min_body_distance_m=self.distances,
            coverage=self.coverages,
            settle_frames=self.settle_used,
            settle_residual_m_s=self.residual,
            settle_at_rest=self.at_rest,
            blanket_draw=self.plan.blanket_draw,
            stage=self.spec.stage,
        )
