"""Cycles settings, render device choice and one render per view layer.

Determinism: the sampling seed is the job's seed (animated per frame, so noise does
not stick to the image), so the same spec and seed give the same frames whenever the
sample count does not depend on wall time (``time_limit_s = 0``). The ``paper``
profile's 10 s limit makes the sample count, and so the noise, time dependent.
"""

from __future__ import annotations

import os
from pathlib import Path

import bpy

from farm.contract import DeviceSettings, RenderDevice, RenderProfile
from farm.errors import FarmError, SettingsError


class DeviceUnavailable(SettingsError):
    """The requested render device does not exist on this machine."""


class RenderError(FarmError):
    """Cycles failed to render or write a frame."""


def configure_cycles(scene: bpy.types.Scene, profile: RenderProfile, seed: int) -> None:
    scene.render.engine = "CYCLES"
    cy = scene.cycles
    cy.samples = profile.max_samples
    cy.time_limit = profile.time_limit_s
    cy.use_adaptive_sampling = profile.adaptive_threshold > 0
    cy.adaptive_threshold = profile.adaptive_threshold
    cy.use_denoising = profile.denoise
    if profile.denoise:
        cy.denoiser = "OPENIMAGEDENOISE"
        cy.denoising_quality = profile.denoise_quality
    cy.max_bounces = profile.max_bounces
    cy.diffuse_bounces = profile.diffuse_bounces
    cy.glossy_bounces = profile.glossy_bounces
    cy.transmission_bounces = profile.transmission_bounces
    cy.transparent_max_bounces = profile.transparent_bounces
    cy.sample_clamp_indirect = profile.clamp_indirect
    cy.denoising_prefilter = profile.denoise_prefilter
    cy.use_light_tree = profile.light_tree
    cy.blur_glossy = profile.filter_glossy
    cy.use_guiding = profile.path_guiding
    cy.seed = int(seed)
    cy.use_animated_seed = True
    cy.use_layer_samples = "USE"  # diagnostic layers set their own few samples
    render = scene.render
    render.film_transparent = True
    render.use_persistent_data = True  # keeps the BVH of static parts between frames
    render.use_border = False
    render.use_crop_to_border = False  # a border render keeps the full frame size
    render.image_settings.file_format = "PNG"
    render.image_settings.color_mode = "RGBA"
    render.image_settings.color_depth = "8"
    render.image_settings.compression = 15
    # 'Standard' keeps the sRGB colours as they are, so the blanket composites onto
    # the photo without the filmic/AgX tone curve washing it out.
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    scene.display_settings.display_device = "sRGB"


#: Drill and test hook: while the file this variable names exists, every
#: :func:`select_device` raises :class:`DeviceUnavailable`. See :func:`injected_device_fault`.
INJECT_DEVICE_FAULT_ENV = "FARM_INJECT_DEVICE_FAULT"


def injected_device_fault() -> str | None:
    """The message of an injected device fault, or None (the normal case).

    A drill and test hook, not a feature: set ``FARM_INJECT_DEVICE_FAULT=/some/path`` in
    a worker's environment and, while that file exists, every job's device selection
    (and the start-up probe, :mod:`blender_jobs.probe`, which selects its device the same
    way) fails with :class:`DeviceUnavailable`, so the job ends with failure class
    ``device`` through the real code path. It is a file, read at each job, rather than
    the variable itself, so that a test or an operator can make a worker that has
    started and passed its probe go sick (create the file) and well again (remove it)
    without restarting it. Unset, or naming a missing file: no effect.
    """
    path = os.environ.get(INJECT_DEVICE_FAULT_ENV)
    if path and os.path.exists(path):
        return f"injected device fault ({path} exists)"
    return None


def select_device(scene: bpy.types.Scene, device: DeviceSettings) -> str:
    """Enable exactly the requested device; a missing GPU is an error, not a fallback.

    Returns a description of the device used (recorded in the result's versions).
    ``gpu_index`` counts the GPUs of the requested type that Cycles sees, which are
    those ``CUDA_VISIBLE_DEVICES`` leaves visible (the driver hides the others), so
    under a scheduler that sets it (Slurm, a container runtime) index 0 is the first
    GPU given to this worker, not the machine's first. An injected fault
    (:func:`injected_device_fault`) is checked first, at every call.
    """
    injected = injected_device_fault()
    if injected is not None:
        raise DeviceUnavailable(injected)
    if device.threads:
        scene.render.threads_mode = "FIXED"
        scene.render.threads = device.threads
    else:
        scene.render.threads_mode = "AUTO"
    if device.device is RenderDevice.CPU:
        if device.gpu_index is not None:
            raise SettingsError("device.gpu_index is set but device.device is 'cpu'")
        scene.cycles.device = "CPU"
        return "CPU"
    kind = device.device.value.upper()  # CUDA | OPTIX
    prefs = bpy.context.preferences.addons["cycles"].preferences
    available = prefs.get_device_types(bpy.context)
    names = [t[0] for t in available]
    if kind not in names:
        raise DeviceUnavailable(
            f"render device {device.device.value!r} requested but Cycles finds no {kind}"
            f" backend on this machine (available GPU backends: {names or 'none'})"
        )
    prefs.compute_device_type = kind
    prefs.refresh_devices()
    gpus = [d for d in prefs.devices if d.type == kind]
    if not gpus:
        # A GPU hidden by CUDA_VISIBLE_DEVICES looks exactly like a missing one: say so.
        visible = os.environ.get("CUDA_VISIBLE_DEVICES")
        hint = "" if visible is None else f" (CUDA_VISIBLE_DEVICES={visible!r})"
        raise DeviceUnavailable(f"render device {kind} requested but no {kind} GPU was found{hint}")
    if device.gpu_index is not None and device.gpu_index >= len(gpus):
        listing = ", ".join(f"{i}: {d.name}" for i, d in enumerate(gpus))
        raise DeviceUnavailable(
            f"device.gpu_index {device.gpu_index} requested but only {len(gpus)} {kind}"
            f" GPU(s) exist ({listing})"
        )
    for d in prefs.devices:
        d.use = False
    chosen = []
    for i, d in enumerate(gpus):
        if device.gpu_index is None or i == device.gpu_index:
            d.use = True
            chosen.append(f"{i}: {d.name}")
    scene.cycles.device = "GPU"
    return f"{kind} [{'; '.join(chosen)}]"


def set_border(scene: bpy.types.Scene, box: tuple[float, float, float, float] | None) -> None:
    """Limit the render to a normalised (min_x, max_x, min_y, max_y) box, or not."""
    render = scene.render
    if box is None:
        render.use_border = False
        return
    render.use_border = True
    render.border_min_x, render.border_max_x, render.border_min_y, render.border_max_y = box


def render_layer(scene: bpy.types.Scene, layer: str, path: Path, *, denoise: bool) -> None:
    """Render one view layer of the current frame to an RGBA PNG.

    Denoising is switched per call on the scene: Cycles 5.0 ignores the view layer's
    own ``use_denoising`` flag (measured), and the diagnostic layers need none.
    """
    scene.cycles.use_denoising = denoise
    scene.render.filepath = str(path)
    try:
        result = bpy.ops.render.render(write_still=True, layer=layer)
    except RuntimeError as exc:
        raise RenderError(
            f"Cycles failed on layer {layer!r} at frame {scene.frame_current}: {exc}"
        ) from exc
    if "FINISHED" not in result or not path.exists():
        raise RenderError(
            f"Cycles did not write {path} (layer {layer!r}, frame {scene.frame_current},"
            f" operator returned {sorted(result)})"
        )
