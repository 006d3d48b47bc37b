"""The job spec: everything one Blender process needs to make one video (or its cloth
track), its stage, and the names and seeds derived from it. Its digest is what makes
two renders the same video.
"""

from __future__ import annotations

import hashlib
from enum import StrEnum
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, model_validator

from farm.contract.model import FrozenModel
from farm.contract.rendering import DeviceSettings, RenderProfile
from farm.contract.scene import SceneSettings

SPLITS: tuple[str, ...] = ("train", "validation", "test")

#: The paper's restart rule: the next video of a subject starts at least this many
#: frames after the previous video's start.
MIN_RESTART_GAP = 48


class Diagnostics(FrozenModel):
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
    output frame to the spec's ``cloth_track`` (:mod:`farm.scene.cloth_track`);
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
#: The same for fields added inside the scene's blanket and cloth tables.
_NESTED_SCENE_FIELDS = {
    "blanket": {"rotation_deg": 0.0, "draw": "fixed"},
    "cloth": {"fabric": "paper"},
}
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


class JobSpec(FrozenModel):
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
        scene: dict[str, Any] = {
            k: True for k, v in _SCENE_FIELDS.items() if getattr(self.scene, k) == v
        }
        for table, fields in _NESTED_SCENE_FIELDS.items():
            model = getattr(self.scene, table)
            left_out = {k: True for k, v in fields.items() if getattr(model, k) == v}
            if left_out:
                scene[table] = left_out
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
