"""The job contract: one job spec in, one job result out, both JSON on disk.

The scheduler, the worker and the Blender process (``python -m blender_jobs``) all
speak through these models and nothing else, so a job can be planned on one machine,
carried by Celery as a job id, and rendered on another. Every number the paper leaves
open (fall-off threshold, bed distance, blanket size and start distance) is a field
of :class:`SceneSettings` with a documented default, and is recorded in each video's
``meta.json`` through the spec.
"""

from __future__ import annotations

import hashlib
from enum import StrEnum
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

SPLITS: tuple[str, ...] = ("train", "validation", "test")

#: The paper's restart rule: the next video of a subject starts at least this many
#: frames after the previous video's start.
MIN_RESTART_GAP = 48


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


#: Collider friction and bending stiffness of the blanket (measured: see their docs).
FRICTION_DEFAULT = 80.0
FRICTION_DOC = (
    "Friction of the cloth on the colliders (Blender collision ``cloth_friction``, 0..80;"
    " the paper does not say, Blender's default is 5). A person standing in 3DPW lies on"
    " the bed as on their side or back, and the legs are a lower ridge than the hips and"
    " chest: with 5 the blanket slides down that slope to the feet while it settles (the"
    " sample, bed along the body, 75 x 75: off both walkers after 15 and 23 frames, down"
    " a calm sideways subject's legs after 10), with 80, fabric on fabric, both walkers"
    " kept it for all 36 frames asked (measured; see bench/bench_fidelity.py)."
)
BENDING_DEFAULT = 0.5
BENDING_DOC = "Bending stiffness of the cloth (Blender's default 0.5; the paper says nothing)."


class ClothSettings(_Model):
    """Cloth simulation of the blanket (paper, section Cloth simulation)."""

    grid: int = Field(75, ge=2, le=400, description="Rectangles per side of the blanket plane.")
    render_subdivision: int = Field(
        1, ge=0, le=4, description="Levels of the render-only subdivision modifier."
    )
    quality_steps: int = Field(15, ge=1, description="Cloth simulation steps per frame.")
    collision_steps: int = Field(10, ge=1, description="Collision steps per frame.")
    collision_distance_m: float = Field(0.0005, gt=0, description="Collision distance (0.5 mm).")
    self_collision: bool = Field(False, description="Cloth self collision (off in the paper).")
    settle_frames: int = Field(
        24, ge=0, description="Frames simulated before the first output (paper: 24)."
    )
    settle_max_frames: int = Field(
        72,
        ge=0,
        description=(
            "Beyond the paper: settling goes on past ``settle_frames`` until the blanket is"
            " at rest (its fastest vertex slower than ``rest_speed_m_s``), at most this many"
            " frames in all. The frames used and the residual speed are in ``meta.json``."
        ),
    )
    rest_speed_m_s: float = Field(
        0.1,
        gt=0,
        description=(
            "The blanket is at rest when no cloth vertex moves faster than this (0.1 m/s"
            " is 3.3 mm per frame at 30 fps). After the paper's 24 frames the fastest"
            " vertex of a 75 x 75 blanket dropped onto the sample's bodies still moved 0.8-2"
            " m/s, 0.1-0.8 m/s after 72 (its free edges; measured)."
        ),
    )
    mass_kg: float = Field(0.3, gt=0, description="Vertex mass of the cloth (Blender default).")
    gravity_m_s2: float = Field(9.81, ge=0, description="Gravity, perpendicular to the bed.")
    body_friction: float = Field(
        FRICTION_DEFAULT,
        ge=0,
        le=80,
        description=FRICTION_DOC,
    )
    bending_stiffness: float = Field(
        BENDING_DEFAULT,
        ge=0,
        description=BENDING_DOC,
    )
    air_damping: float = Field(
        1.0,
        ge=0,
        description="Air viscosity slowing the cloth's motion (Blender's default 1).",
    )
    collider_thickness_m: float = Field(
        0.02,
        ge=0,
        description=(
            "Outer collision thickness of body and bed (Blender's default 2 cm): the"
            " blanket rests this far plus ``collision_distance_m`` above them."
        ),
    )


class BlanketPlacement(_Model):
    """Blanket size and where it starts, in the bed's axes.

    ``up`` is the bed's up axis (the body's long axis, or the camera's up: see
    ``SceneSettings.bed_axes``), ``right`` the third axis. ``center_up`` is the blanket
    centre's offset from the body's centre along ``up``, as a fraction of the body's
    extent along ``up`` (negative: towards the feet). The defaults are the ``paper``
    preset: a blanket over the legs and feet, as the paper's output was.
    """

    width_m: float = Field(1.5, gt=0, description="Extent along the bed's right axis.")
    length_m: float = Field(1.2, gt=0, description="Extent along the bed's up axis.")
    center_up: float = Field(
        -0.3,
        ge=-1.5,
        le=1.5,
        description=(
            "Centre offset along ``up`` as a fraction of the body's extent. At -0.3 a 1.2 m"
            " blanket reaches from the hips to past the feet of a standing body, the"
            ' paper\'s "mostly only occluding the legs and feet, and not the upper body".'
            " (Before the bed was laid along the body and the friction raised, a blanket"
            " centred there slid off the legs, so the default had been the torso, 0.2,"
            " which covered the head in 80-100% of frames.)"
        ),
    )
    center_right: float = Field(0.0, ge=-1.5, le=1.5)
    start_distance_m: float = Field(
        0.05,
        description=(
            "Gap between the body's point nearest the camera and the blanket, towards the"
            " camera. Negative places the blanket behind the body (used to test holdouts)."
        ),
    )


BLANKET_PRESETS: dict[str, BlanketPlacement] = {
    "paper": BlanketPlacement(),
    # A single bed blanket (1.5 x 2.0 m) from the shoulders to past the feet: the
    # full-body occlusions the paper's discussion asks for, the head left free.
    "full_body": BlanketPlacement(width_m=1.5, length_m=2.0, center_up=-0.25),
}


class SceneSettings(_Model):
    """The scene around one subject (paper, section Positioning)."""

    bed_axes: Literal["camera_ray", "camera_axes", "body_axis"] = Field(
        "body_axis",
        description=(
            "How the paper's axes at the farthest vertex are read (farm.render.geometry.bed_axes):"
            " ``camera_ray`` (away = the ray from the camera through that vertex),"
            " ``camera_axes`` (the camera's forward and up axes: the bed parallel to the"
            " image plane) or ``body_axis`` (up = the body's long axis, away = the camera's"
            " forward made orthogonal to it: the bed parallel to the body, so gravity has no"
            " component along the body when the camera looks down at it)."
        ),
    )
    bed_clearance: Literal["first_frame", "track"] = Field(
        "track",
        description=(
            "``first_frame``: the bed is ``bed_distance_m`` behind the first frame's"
            " farthest vertex (paper). ``track``: behind the deepest point any output frame's"
            " body reaches along the bed's normal, so a limb swinging back later never cuts"
            " into the bed and pinches the blanket against it."
        ),
    )
    bed_centre: Literal["farthest_vertex", "body"] = Field(
        "body",
        description=(
            "Where the bed is centred in its plane: on the farthest vertex (the paper's"
            " origin) or on the middle of the body's extent. Centred on a vertex near the"
            " head or the heels, a 3 m bed ends a few centimetres past the other end of the"
            " body, and a blanket hanging over that edge never comes to rest."
        ),
    )
    bed_distance_m: float = Field(
        0.05, ge=0, description="Gap between the body's farthest vertex and the bed."
    )
    bed_size_m: tuple[float, float, float] = Field(
        (3.0, 3.0, 0.3), description="Bed cuboid: right, up, thickness."
    )
    blanket: BlanketPlacement = BlanketPlacement()
    cloth: ClothSettings = ClothSettings()
    falloff_threshold_m: float = Field(
        0.15,
        gt=0,
        description=(
            "The video stops when the blanket's vertex nearest the body is farther than"
            " this from the body."
        ),
    )
    min_coverage: float = Field(
        0.15,
        ge=0,
        le=1,
        description=(
            "Beyond the paper: the video also stops when the blanket hides less than this"
            " share of the subject's torso and leg joints (farm.render.geometry.TORSO_LEG_JOINTS,"
            " seen from the camera) for ``coverage_frames`` frames in a row (a blanket slid"
            " down to the feet passes the fall-off check but occludes nothing). Those frames"
            " are left out of the video, so every output frame is an occlusion example;"
            " 0 turns the check off."
        ),
    )
    coverage_frames: int = Field(
        5, ge=1, description="Consecutive frames of too little coverage that stop the video."
    )
    blowup_max_distance_m: float = Field(
        5.0, gt=0, description="A cloth vertex farther than this from the body is a blow-up."
    )
    blowup_max_stretch: float = Field(
        4.0, gt=1, description="An edge longer than this times its rest length is over-stretched."
    )
    blowup_stretched_fraction: float = Field(
        0.01,
        ge=0,
        lt=1,
        description=(
            "A blow-up is more than this fraction of edges over-stretched. Blender's cloth"
            " snags a few edges on a limb for a frame or two (up to ~10x on 0.2 % of a"
            " 75 x 75 blanket, measured) and recovers; an explosion stretches large parts."
        ),
    )
    body_driver: Literal["mesh_cache", "shape_keys"] = Field(
        "mesh_cache",
        description=(
            "How the body follows the ground truth in Blender: a PC2 file read by a Mesh"
            " Cache modifier (default), or one shape key per frame (bench comparison)."
        ),
    )
    other_subjects: Literal["holdout", "none"] = Field(
        "holdout",
        description=(
            "The sequence's other subjects (3DPW's two-person sequences): 'holdout' loads"
            " their ground-truth bodies as holdouts without collision, so the cloth never"
            " touches them (one body per video, as in the paper) but a person in front of"
            " the blanket hides it, as in the real scene; also in frames where 3DPW marks a"
            " subject's camera pose invalid (the body is less exact there, but a blanket"
            " over a nearer person is the worse error). 'none' leaves them out, so a blanket"
            " on the far subject is composited over the nearer person."
        ),
    )
    sun_strength: float = Field(3.0, ge=0)
    sun_elevation_deg: float = Field(50.0)
    look: Literal["colour", "varied"] = Field(
        "colour",
        description=(
            "What each video's seed draws. 'colour' (the paper): only the blanket's colour,"
            " uniform in RGB, in the sun above. 'varied': also a procedural fabric pattern"
            " (plain, stripes, checks or heather, in the blanket's UV space so it folds with"
            " the cloth, its second colour and scale drawn too) and the light (the sun within"
            " 30 degrees of the direction above, never below 15 degrees over the bed, its"
            " strength x0.6-1.4, the grey world's fill x0.6-1.8): farm.render.scene_plan."
            "draw_look. The colour of a seed is the same with either; the simulation is too,"
            " so the variants of one simulation (--variants) differ in their whole look."
        ),
    )

    @classmethod
    def preset(cls, name: str) -> SceneSettings:
        """The paper's scene, or the full-body variant the paper's discussion asks for."""
        if name not in BLANKET_PRESETS:
            raise ValueError(
                f"unknown blanket preset {name!r}; expected one of {list(BLANKET_PRESETS)}"
            )
        return cls(blanket=BLANKET_PRESETS[name])


class RenderDevice(StrEnum):
    CPU = "cpu"
    CUDA = "cuda"
    OPTIX = "optix"


class RenderProfile(_Model):
    """Cycles settings. ``paper``: up to 1000 samples per pixel, 10 s per frame."""

    name: str = "paper"
    max_samples: int = Field(1000, ge=1)
    time_limit_s: float = Field(10.0, ge=0, description="0 means no limit.")
    adaptive_threshold: float = Field(0.01, ge=0)
    denoise: bool = True
    denoise_quality: Literal["HIGH", "BALANCED", "FAST"] = Field(
        "HIGH", description="OpenImageDenoise quality (BALANCED is several times faster)."
    )
    resolution_scale: float = Field(
        1.0, gt=0, le=1.0, description="Fraction of the source image size to render at."
    )
    crop_to_blanket: bool = Field(
        False, description="Border render limited to the blanket's projected bounding box."
    )
    # Light paths (Cycles' own defaults, the paper's: it names no other). The blanket is
    # a diffuse cloth lit by one sun and a grey world, so paths past a bounce or two
    # carry little light and much of the noise.
    max_bounces: int = Field(12, ge=0, description="Bounces of any kind, at most.")
    diffuse_bounces: int = Field(4, ge=0)
    glossy_bounces: int = Field(4, ge=0)
    transmission_bounces: int = Field(12, ge=0)
    transparent_bounces: int = Field(8, ge=0)
    clamp_indirect: float = Field(
        10.0, ge=0, description="Clamp of indirect light per sample (0: none); fewer fireflies."
    )
    denoise_prefilter: Literal["NONE", "FAST", "ACCURATE"] = Field(
        "ACCURATE",
        description=(
            "How OpenImageDenoise treats its albedo and normal guides: ACCURATE denoises"
            " them first (two more passes), FAST takes them as they are (a plain cloth's"
            " albedo and normals are nearly noise-free already)."
        ),
    )
    light_tree: bool = Field(True, description="Cycles' light tree (one sun: little to gain).")
    filter_glossy: float = Field(
        1.0, ge=0, description="Blur of glossy reflections after a bounce (less noise)."
    )
    path_guiding: bool = Field(
        False, description="Cycles' path guiding (CPU only): learns where indirect light is."
    )

    @classmethod
    def named(cls, name: str) -> RenderProfile:
        if name not in RENDER_PROFILES:
            raise ValueError(
                f"unknown render profile {name!r}; expected one of {list(RENDER_PROFILES)}"
            )
        return RENDER_PROFILES[name]


RENDER_PROFILES: dict[str, RenderProfile] = {
    "paper": RenderProfile(),
    "fast": RenderProfile(
        name="fast",
        max_samples=32,
        time_limit_s=0.0,
        adaptive_threshold=0.05,
        denoise=True,
        denoise_quality="BALANCED",
        crop_to_blanket=True,
    ),
    # Measured against an 8192-sample reference in bench/bench_render_quality.py: the
    # cheapest tried with a mean SSIM >= 0.98 (fast: 0.974). The blanket is diffuse
    # cloth under one sun and a grey world: past two diffuse bounces and one glossy the
    # paths carry little light and much noise; without the light tree each sample costs
    # a third less here, and the extra samples buy back more than it loses.
    "balanced": RenderProfile(
        name="balanced",
        max_samples=96,
        time_limit_s=0.0,
        adaptive_threshold=0.02,
        denoise=True,
        denoise_quality="HIGH",
        crop_to_blanket=True,
        max_bounces=4,
        diffuse_bounces=2,
        glossy_bounces=1,
        transmission_bounces=0,
        transparent_bounces=2,
        light_tree=False,
    ),
}


#: A worker's ``--threads`` for its Blender job processes: ``blender_jobs.threads``
#: imports ``bpy`` under it (TBB's task scheduler, which the cloth solver uses, counts
#: the threads it may start once, at that import).
THREADS_ENV = "BLANKETGEN_THREADS"
#: The thread-pool sizes that numpy's BLAS, OpenMP and torch (the SMPL skinning of a
#: job's inputs) read when they load.
POOL_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def thread_cap_env(threads: int) -> dict[str, str]:
    """The environment that caps a job process at ``threads`` CPU threads (0: none):
    ``scene.render.threads`` alone caps Cycles only, not the cloth solver."""
    if threads <= 0:
        return {}
    return {THREADS_ENV: str(threads), **{v: str(threads) for v in POOL_THREAD_VARS}}


class DeviceSettings(_Model):
    device: RenderDevice = RenderDevice.CPU
    gpu_index: int | None = Field(None, ge=0, description="Which GPU; None uses all of the type.")
    threads: int = Field(0, ge=0, description="CPU render threads; 0 lets Cycles decide.")


class Diagnostics(_Model):
    """Extra outputs for tests and review; off in production runs."""

    body_silhouette: bool = Field(
        False, description="Also render the body's silhouette through the job camera."
    )
    blanket_without_holdout: bool = Field(
        False, description="Also render the blanket alpha with body hidden (holdout checks)."
    )


class JobStage(StrEnum):
    """Which part of a video one Blender process makes.

    ``all`` simulates the cloth and renders it in one process (one job per video);
    ``simulate`` runs the cloth solver only and writes the blanket's vertices at every
    output frame to the spec's ``cloth_track`` (:mod:`farm.render.cloth_track`);
    ``render`` reads that track, poses the blanket from it without any cloth solver,
    and renders (and the worker composites) the video. One track can feed several
    renders, each a variant with its own seed: its own colour and noise.
    """

    ALL = "all"
    SIMULATE = "simulate"
    RENDER = "render"


#: The spec fields of the stage split; left out of a spec's digest at their defaults,
#: so that a combined job's digest is what it was before the split existed.
_STAGE_FIELDS = {"stage": JobStage.ALL, "cloth_track": None, "variant": 0}
#: The scene fields added since finished videos were first recognised by their digest;
#: left out of it at their defaults in the same way, so that a spec that does not use
#: them keeps the digest it had before they existed.
_SCENE_FIELDS = {"look": "colour"}
#: The render profile's light-path and sampling fields, left out of the digest at
#: Cycles' defaults for the same reason.
_LIGHT_PATH_FIELDS = (
    "max_bounces",
    "diffuse_bounces",
    "glossy_bounces",
    "transmission_bounces",
    "transparent_bounces",
    "clamp_indirect",
    "denoise_prefilter",
    "light_tree",
    "filter_glossy",
    "path_guiding",
)


class JobSpec(_Model):
    """Everything one Blender process needs to make one video (or its cloth track)."""

    schema_version: Literal[1] = 1
    run: str = Field("local", pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    dataset_root: Path
    smpl_dir: Path
    split: str
    sequence: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,128}$")
    subject: int = Field(ge=0, le=9)
    start_frame: int = Field(ge=0)
    frame_limit: int | None = Field(None, ge=1, description="Stop after this many output frames.")
    seed: int = Field(ge=0, lt=2**31)
    profile: RenderProfile = RenderProfile()
    scene: SceneSettings = SceneSettings()
    device: DeviceSettings = DeviceSettings()
    diagnostics: Diagnostics = Diagnostics()
    output_dir: Path = Field(description="Where this job writes its renders and result.json.")
    stage: JobStage = Field(JobStage.ALL, description="Simulate and render, or one of them.")
    cloth_track: Path | None = Field(
        None, description="The cloth track a simulate job writes and a render job reads."
    )
    variant: int = Field(
        0, ge=0, le=99, description="Which render of one simulation (its own seed and video)."
    )

    @model_validator(mode="after")
    def _check_split(self) -> JobSpec:
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {self.split!r}")
        if self.stage is not JobStage.ALL and self.cloth_track is None:
            raise ValueError(f"a {self.stage.value} job needs a cloth_track")
        if self.stage is JobStage.SIMULATE and self.variant:
            raise ValueError("a simulate job makes the track of every variant: variant 0")
        return self

    @property
    def video_name(self) -> str:
        return video_name(self.sequence, self.subject, self.start_frame, self.variant)

    @property
    def track_name(self) -> str:
        """The name of the video's simulation (shared by its variants)."""
        return video_name(self.sequence, self.subject, self.start_frame)

    def for_stage(self, stage: JobStage, cloth_track: Path, variant: int = 0) -> JobSpec:
        """This video's job of one stage: its cloth track and, for the ``variant``-th
        render of the simulation, that variant's seed (:func:`variant_seed`). Checked as
        any spec is (a simulate job has no variant)."""
        return JobSpec.model_validate(
            {
                **self.model_dump(),
                "stage": stage,
                "cloth_track": cloth_track,
                "variant": variant,
                "seed": variant_seed(self.seed, variant),
            }
        )

    def digest(self) -> str:
        """Stable hash of the spec (what makes two renders comparable). Fields added to
        the spec later (:data:`_STAGE_FIELDS`, :data:`_SCENE_FIELDS`,
        :data:`_LIGHT_PATH_FIELDS`) count only away from their defaults, so the videos
        made before them keep their digest."""
        exclude: dict[str, Any] = {
            k: True for k, v in _STAGE_FIELDS.items() if getattr(self, k) == v
        }
        scene = {k for k, v in _SCENE_FIELDS.items() if getattr(self.scene, k) == v}
        if scene:
            exclude["scene"] = scene
        defaults = RenderProfile.model_fields
        profile = {k for k in _LIGHT_PATH_FIELDS if getattr(self.profile, k) == defaults[k].default}
        if profile:
            exclude["profile"] = profile
        return hashlib.sha256(self.model_dump_json(exclude=exclude).encode()).hexdigest()[:16]


def video_name(sequence: str, subject: int, start_frame: int, variant: int = 0) -> str:
    """Folder name of one augmented video: ``<sequence>_s<subject>_f<start:05d>``, and
    ``_v<variant>`` for the second and later renders of one simulation."""
    base = f"{sequence}_s{subject}_f{start_frame:05d}"
    return f"{base}_v{variant}" if variant else base


def variant_seed(seed: int, variant: int) -> int:
    """The seed of a simulation's ``variant``-th render (variant 0: the seed itself)."""
    if not variant:
        return seed
    key = f"{seed}/variant/{variant}".encode()
    return int.from_bytes(hashlib.sha256(key).digest()[:4], "big") & 0x7FFFFFFF


def derive_seed(run: str, split: str, sequence: str, subject: int, start_frame: int) -> int:
    """Deterministic per-job seed, so a re-planned run draws the same blanket colours."""
    key = f"{run}/{split}/{sequence}/{subject}/{start_frame}".encode()
    return int.from_bytes(hashlib.sha256(key).digest()[:4], "big") & 0x7FFFFFFF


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


class StageTimings(_Model):
    prepare_s: float = 0.0
    scene_s: float = 0.0
    settle_s: float = 0.0
    simulate_s: float = 0.0
    render_s: float = 0.0
    #: CPU seconds of the render (all of Blender's threads): Cycles' cost on a shared
    #: machine, where wall seconds depend on what else runs (the benches read it).
    render_cpu_s: float = 0.0
    composite_s: float = 0.0
    #: Promotion into the output root (a rename, or the object store's upload): measured
    #: by the worker after the manifest is written, so it is in the ledger's copy of the
    #: result (and the metrics), not in ``meta.json``.
    upload_s: float = 0.0
    total_s: float = 0.0


class GroundTruthCheck(_Model):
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


class JobResult(_Model):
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


RESULT_FILE = "result.json"
SPEC_FILE = "job.json"
#: Blender writes one RGBA render per output frame: ``render_<frame:05d>.png``.
RENDER_PATTERN = "render_{frame:05d}.png"
SILHOUETTE_PATTERN = "silhouette_{frame:05d}.png"
NO_HOLDOUT_PATTERN = "noholdout_{frame:05d}.png"
#: Progress lines on the Blender process's stdout: ``BLANKETGEN_PROGRESS {json}``.
PROGRESS_PREFIX = "BLANKETGEN_PROGRESS "
