"""The job result: what one Blender process did (``result.json``), why it stopped,
and how a failure is classed (content failures count toward the attempt cap,
infrastructure failures do not).
"""

from __future__ import annotations

from enum import StrEnum
from typing import Literal

from pydantic import Field

from farm.contract.job_spec import JobSpec, JobStage
from farm.contract.model import FrozenModel
from farm.contract.scene import BlanketDraw


class StopReason(StrEnum):
    END_OF_SEQUENCE = "end_of_sequence"
    BLANKET_FELL_OFF = "blanket_fell_off"
    LOW_COVERAGE = "low_coverage"  # the blanket hides too little of the body
    SIMULATION_UNSTABLE = "simulation_unstable"
    INVALID_CAMERA_POSE = "invalid_camera_pose"
    FRAME_LIMIT = "frame_limit"
    ERROR = "error"


class FailureClass(StrEnum):
    """Why an attempt failed. Content failures count toward the attempt cap."""

    BAD_INPUT = "bad_input"  # validation error: fails at once, no retry
    SIMULATION = "simulation"  # content: counts toward the cap
    RENDER = "render"  # content
    LOST_WORKER = "lost_worker"  # infrastructure: does not count
    KILLED = "killed"  # infrastructure
    OUT_OF_MEMORY = "out_of_memory"  # infrastructure
    STORAGE = "storage"  # infrastructure
    TIMEOUT = "timeout"  # infrastructure
    DEVICE = "device"  # infrastructure: the requested GPU is missing on this worker
    INTERNAL = "internal"  # a bug: counts toward the cap
    CANCELLED = "cancelled"  # an operator cancelled the job (farm cancel): not retried


INFRASTRUCTURE_FAILURES = frozenset(
    {
        FailureClass.LOST_WORKER,
        FailureClass.KILLED,
        FailureClass.OUT_OF_MEMORY,
        FailureClass.STORAGE,
        FailureClass.TIMEOUT,
        FailureClass.DEVICE,
    }
)


class StageTimings(FrozenModel):
    prepare_s: float = 0.0
    scene_s: float = 0.0
    settle_s: float = 0.0
    simulate_s: float = 0.0
    render_s: float = 0.0
    #: CPU seconds of the render (all of Blender's threads): Cycles' cost on a shared
    #: machine, where wall seconds depend on what else runs (the benches read it).
    render_cpu_s: float = 0.0
    #: ``render_cpu_s`` split by Cycles' phases (``blender_jobs/render_phases.py``):
    #: scene sync, BVH build, path tracing (with the denoiser, which Cycles 5.0 does
    #: not report apart), the denoiser's set-up, and the PNG's write with the Python
    #: around the render calls.
    render_sync_cpu_s: float = 0.0
    render_bvh_cpu_s: float = 0.0
    render_path_trace_cpu_s: float = 0.0
    render_denoise_cpu_s: float = 0.0
    render_write_cpu_s: float = 0.0
    composite_s: float = 0.0
    #: The video's ``labels.npz`` (ground truth, occlusion) on the worker, after the
    #: compositing; in ``meta.json`` like it.
    labels_s: float = 0.0
    #: CPU seconds of the stages (``time.process_time``: every thread of the process
    #: that ran them, Blender's for prepare to simulate, the worker's for composite and
    #: labels): what ``bench/bench_throughput.py`` splits a run's CPU by.
    prepare_cpu_s: float = 0.0
    scene_cpu_s: float = 0.0
    settle_cpu_s: float = 0.0
    simulate_cpu_s: float = 0.0
    composite_cpu_s: float = 0.0
    labels_cpu_s: float = 0.0
    #: The Blender process's CPU seconds from its start to its result: the stages above
    #: plus its start, its imports (numpy, torch, bpy) and whatever runs between stages.
    process_cpu_s: float = 0.0
    #: Promotion into the output root (a rename, or the object store's upload): measured
    #: by the worker after the manifest is written, so it is in the ledger's copy of the
    #: result (and the metrics), not in ``meta.json``.
    upload_s: float = 0.0
    total_s: float = 0.0


class GroundTruthCheck(FrozenModel):
    """Does the video's SMPL ground truth match the person in the image?

    3DPW's ``poses2d`` (OpenPose detections) are compared with the subject's projected
    SMPL joints, frame by frame (:mod:`farm.labels.gt_check`). The paper excluded 172
    videos by hand because the ground truth was off the person; a video whose frames
    disagree often enough is flagged ``suspect`` for an operator to review. Nothing
    is excluded without one.
    """

    threshold: float = Field(
        description="Frame error (share of the box size) above which a frame counts as a mismatch."
    )
    evidence_frames: int = Field(ge=0, description="Frames with enough confident detections.")
    missing_frames: int = Field(
        ge=0,
        description="Frames without enough confident detections: neither good nor bad"
        " evidence, left out of the share.",
    )
    over_frames: int = Field(ge=0, description="Evidence frames over the threshold.")
    median_error: float | None = Field(None, description="Median frame error (None: no evidence).")
    over_share: float | None = Field(None, description="over_frames / evidence_frames.")
    worst_frames: list[int] = Field(default_factory=list, description="Source frames, worst first.")
    worst_errors: list[float] = Field(default_factory=list)
    suspect: bool = False
    reason: str = ""


class JobResult(FrozenModel):
    """What one Blender process did, written as ``result.json`` in the output dir."""

    schema_version: Literal[1] = 1
    spec_digest: str
    video: str
    frames_written: list[int] = Field(description="Source frame numbers rendered, in order.")
    stop_frame: int | None = Field(
        None, description="First source frame not in the video (None: ran to the end)."
    )
    stop_reason: StopReason
    failure_class: FailureClass | None = None
    message: str = ""
    timings: StageTimings = StageTimings()
    per_frame_simulate_s: float = 0.0
    per_frame_render_s: float = 0.0
    blanket_color: tuple[float, float, float]
    versions: dict[str, str] = Field(default_factory=dict)
    min_body_distance_m: list[float] = Field(
        default_factory=list, description="Per output frame: blanket-to-body distance check."
    )
    coverage: list[float] = Field(
        default_factory=list,
        description="Per output frame: share of the torso and leg joints the blanket hides.",
    )
    settle_frames: int = Field(0, ge=0, description="Frames simulated before the first output.")
    settle_residual_m_s: float | None = Field(
        None, description="Fastest cloth vertex at the end of settling (m/s)."
    )
    settle_at_rest: bool | None = Field(
        None,
        description=(
            "Whether the blanket came to rest (residual below the cloth's rest speed)"
            " before the settle cap; False: the cap was hit (a render stage: as its"
            " simulation's track says). None: not known (an older track)."
        ),
    )
    blanket_draw: BlanketDraw | None = Field(
        None,
        description="What a varied blanket drew for this video (None: a fixed preset).",
    )
    ground_truth: GroundTruthCheck | None = Field(
        None, description="The 2D check of the subject's ground truth (None: not labelled)."
    )
    stage: JobStage = Field(JobStage.ALL, description="What the process made (see JobStage).")
    cloth_track_sha256: str | None = Field(
        None, description="The cloth track written (simulate) or read (render), by checksum."
    )

    @property
    def ok(self) -> bool:
        return self.stop_reason is not StopReason.ERROR

    @classmethod
    def failure(
        cls, spec: JobSpec | None, failure: FailureClass, message: str, total_s: float
    ) -> JobResult:
        """The result of a job that failed before it could report more: no frames, no
        colour, only its total time. The Blender process and the worker build it alike
        (the worker when Blender died without a result); ``spec`` is None when the spec
        itself could not be read, and the result then names no video."""
        return cls(
            spec_digest=spec.digest() if spec is not None else "",
            video=spec.video_name if spec is not None else "",
            frames_written=[],
            stop_reason=StopReason.ERROR,
            failure_class=failure,
            message=message,
            timings=StageTimings(total_s=total_s),
            blanket_color=(0.0, 0.0, 0.0),
        )
