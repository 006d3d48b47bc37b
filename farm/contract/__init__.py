"""The job contract: one job spec in, one job result out, both JSON on disk.

The scheduler, the worker and the Blender process (``python -m blender_jobs``) all
speak through these models and nothing else, so a job can be planned on one machine,
carried by Celery as a job id, and rendered on another. One module per concept: the
scene (:mod:`.scene`), how it renders (:mod:`.rendering`), the spec (:mod:`.job_spec`),
the result (:mod:`.job_result`), the work dir's file names (:mod:`.work_files`) and
the lines on the Blender process's pipes (:mod:`.pipe`); every public name is
importable from here.
"""

from __future__ import annotations

from farm.contract.job_result import (
    INFRASTRUCTURE_FAILURES,
    FailureClass,
    GroundTruthCheck,
    JobResult,
    StageTimings,
    StopReason,
)
from farm.contract.job_spec import (
    MIN_RESTART_GAP,
    SPLITS,
    Diagnostics,
    JobSpec,
    JobStage,
    derive_seed,
    variant_seed,
    video_name,
)
from farm.contract.pipe import (
    EXIT_BAD_INPUT,
    EXIT_FAILED,
    EXIT_OK,
    EXIT_RESULT_UNWRITTEN,
    EXIT_SESSION_UNCLEAN,
    JOB_END_PREFIX,
    JOB_START_PREFIX,
    PROBE_PREFIX,
    PROGRESS_PREFIX,
    RESULT_LINE_PREFIX,
    SERVE_FLAG,
)
from farm.contract.rendering import (
    DEFAULT_PROFILE,
    POOL_THREAD_VARS,
    RENDER_PROFILES,
    THREADS_ENV,
    DeviceSettings,
    RenderDevice,
    RenderProfile,
    thread_cap_env,
)
from farm.contract.scene import (
    BENDING_DEFAULT,
    BENDING_DOC,
    BLANKET_PRESETS,
    FABRICS,
    FRICTION_DEFAULT,
    FRICTION_DOC,
    BlanketDraw,
    BlanketPlacement,
    ClothSettings,
    Fabric,
    FabricName,
    LimbName,
    SceneSettings,
)
from farm.contract.work_files import (
    NO_HOLDOUT_PATTERN,
    RENDER_PATTERN,
    RESULT_FILE,
    SILHOUETTE_PATTERN,
    SPEC_FILE,
)

__all__ = [
    "BENDING_DEFAULT",
    "BENDING_DOC",
    "BLANKET_PRESETS",
    "BlanketDraw",
    "BlanketPlacement",
    "ClothSettings",
    "DeviceSettings",
    "Diagnostics",
    "EXIT_BAD_INPUT",
    "EXIT_FAILED",
    "EXIT_OK",
    "EXIT_RESULT_UNWRITTEN",
    "EXIT_SESSION_UNCLEAN",
    "FABRICS",
    "FRICTION_DEFAULT",
    "FRICTION_DOC",
    "Fabric",
    "FabricName",
    "LimbName",
    "FailureClass",
    "GroundTruthCheck",
    "INFRASTRUCTURE_FAILURES",
    "JOB_END_PREFIX",
    "JOB_START_PREFIX",
    "JobResult",
    "JobSpec",
    "JobStage",
    "MIN_RESTART_GAP",
    "NO_HOLDOUT_PATTERN",
    "POOL_THREAD_VARS",
    "PROBE_PREFIX",
    "PROGRESS_PREFIX",
    "RENDER_PATTERN",
    "DEFAULT_PROFILE",
    "RENDER_PROFILES",
    "RESULT_FILE",
    "RESULT_LINE_PREFIX",
    "RenderDevice",
    "RenderProfile",
    "SERVE_FLAG",
    "SILHOUETTE_PATTERN",
    "SPEC_FILE",
    "SPLITS",
    "SceneSettings",
    "StageTimings",
    "StopReason",
    "THREADS_ENV",
    "derive_seed",
    "thread_cap_env",
    "variant_seed",
    "video_name",
]
