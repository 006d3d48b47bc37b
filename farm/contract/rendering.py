"""How a job renders: the Cycles profile, the device and the thread cap of its process."""

from __future__ import annotations

from enum import StrEnum
from typing import Any, Literal

from pydantic import Field

from farm.contract.model import FrozenModel


class RenderDevice(StrEnum):
    CPU = "cpu"
    CUDA = "cuda"
    OPTIX = "optix"


class RenderProfile(FrozenModel):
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


#: The light paths of a diffuse cloth under one sun and a grey world (balanced, lean):
#: past two diffuse bounces and one glossy they carry little light and much noise.
_SHORT_PATHS: dict[str, Any] = {
    "max_bounces": 4,
    "diffuse_bounces": 2,
    "glossy_bounces": 1,
    "transmission_bounces": 0,
    "transparent_bounces": 2,
    "light_tree": False,
}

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
        **_SHORT_PATHS,
    ),
}

# The CPU farm's production profile and farm run's default (DEFAULT_PROFILE). In
# bench/bench_throughput.py at 1080 x 1920 against a 1024-sample reference: SSIM
# 0.987 in the blanket's box at 1.04 render CPU-s per frame (fast: 0.991 at 2.93;
# 24 samples: 0.989 at 1.65). The balanced profile's light paths (no light tree),
# the fast profile with half its samples, and OpenImageDenoise's fast prefilter (a plain
# cloth's albedo and normal guides are nearly noise-free: denoising them as well is
# two more passes over the box).
RENDER_PROFILES["lean"] = RenderProfile.model_validate(
    {
        **RENDER_PROFILES["fast"].model_dump(),
        "name": "lean",
        "max_samples": 16,
        "denoise_prefilter": "FAST",
        **_SHORT_PATHS,
    }
)


#: ``farm run``'s (and ``farm submit``'s, ``farm job``'s) profile when none is given:
#: the cheapest with a mean SSIM >= 0.98 in the blanket's box at 1080 x 1920 on CPU
#: (``bench/bench_throughput.py``); ``--profile paper`` for the paper's.
DEFAULT_PROFILE = "lean"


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


class DeviceSettings(FrozenModel):
    device: RenderDevice = RenderDevice.CPU
    gpu_index: int | None = Field(None, ge=0, description="Which GPU; None uses all of the type.")
    threads: int = Field(0, ge=0, description="CPU render threads; 0 lets Cycles decide.")
