"""``python -m blender_jobs.probe --device cpu|cuda|optix [--gpu N] [--threads N]``:
does this machine's render device work? One tiny Cycles render answers it, before a
worker takes any job (ARCHITECTURE.md, "The device probe").
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

from farm.contract.pipe import PROBE_PREFIX

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2

#: The probe image: small enough to take well under a second on a CPU.
SIZE_PX = 16
SAMPLES = 2
#: Linear RGB of the plane's emission, read back from the EXR (no view transform).
EMISSION = (0.8, 0.4, 0.2)
#: Orthographic width of the camera; the plane is 1 unit wide, half the frame.
ORTHO_SCALE = 2.0
COLOUR_TOLERANCE = 0.02


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m blender_jobs.probe",
        description="Render one tiny Cycles frame on a device; print FARM-PROBE {json}.",
    )
    parser.add_argument("--device", required=True, choices=["cpu", "cuda", "optix"])
    parser.add_argument(
        "--gpu", type=int, default=None, help="GPU index among the visible ones (default: all)"
    )
    parser.add_argument("--threads", type=int, default=0, help="CPU threads (0: Cycles decides)")
    return parser.parse_args(argv)


def emit(report: dict[str, Any]) -> None:
    """The result line, flushed at once: Blender's teardown may still crash after it."""
    sys.stdout.write(PROBE_PREFIX + json.dumps(report, separators=(",", ":")) + "\n")
    sys.stdout.flush()


def _build_scene():  # -> bpy.types.Scene
    """A 1x1 emission plane at the origin under an orthographic camera looking down."""
    import bpy

    from blender_jobs.scene import new_empty_scene

    scene = new_empty_scene()
    mesh = bpy.data.meshes.new("ProbePlane")
    h = 0.5
    mesh.from_pydata([(-h, -h, 0), (h, -h, 0), (h, h, 0), (-h, h, 0)], [], [(0, 1, 2, 3)])
    mesh.update()
    plane = bpy.data.objects.new("ProbePlane", mesh)
    scene.collection.objects.link(plane)
    mat = bpy.data.materials.new("ProbeEmission")  # node-based already in Blender 5
    nodes = mat.node_tree.nodes
    nodes.clear()
    emission = nodes.new("ShaderNodeEmission")
    emission.inputs["Color"].default_value = (*EMISSION, 1.0)
    emission.inputs["Strength"].default_value = 1.0
    out = nodes.new("ShaderNodeOutputMaterial")
    mat.node_tree.links.new(emission.outputs["Emission"], out.inputs["Surface"])
    mesh.materials.append(mat)

    cam_data = bpy.data.cameras.new("ProbeCamera")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = ORTHO_SCALE
    camera = bpy.data.objects.new("ProbeCamera", cam_data)
    camera.location = (0.0, 0.0, 5.0)  # default orientation looks down -Z
    scene.collection.objects.link(camera)
    scene.camera = camera

    render = scene.render
    render.resolution_x = render.resolution_y = SIZE_PX
    render.resolution_percentage = 100
    scene.frame_set(1)
    return scene


def _configure(scene) -> None:  # scene: bpy.types.Scene
    """The jobs' Cycles settings, cut to a couple of samples, written as float EXR."""
    from blender_jobs.render import configure_cycles
    from farm.contract import RenderProfile

    profile = RenderProfile(
        name="probe", max_samples=SAMPLES, time_limit_s=0.0, adaptive_threshold=0.0, denoise=False
    )
    configure_cycles(scene, profile, seed=0)
    scene.render.use_persistent_data = False  # one frame: nothing to keep
    settings = scene.render.image_settings
    settings.file_format = "OPEN_EXR"  # float: a NaN from a broken device stays a NaN
    settings.color_mode = "RGBA"
    settings.color_depth = "32"


def check_pixels(pixels: Any) -> None:
    """Raise RenderError unless the image shows the plane: finite, the plane's colour
    in the middle, transparent in the corners (an all-black or all-NaN frame from a
    broken device, or an empty one, fails here rather than in the first job)."""
    import numpy as np

    from blender_jobs.render import RenderError

    img = np.asarray(pixels, dtype=np.float32)
    if img.size != SIZE_PX * SIZE_PX * 4:
        raise RenderError(f"probe image has {img.size} values, expected {SIZE_PX}x{SIZE_PX} RGBA")
    img = img.reshape(SIZE_PX, SIZE_PX, 4)
    bad = int((~np.isfinite(img)).sum())
    if bad:
        raise RenderError(f"probe image has {bad} non-finite values (NaN or inf)")
    q = SIZE_PX // 4  # the plane covers the middle half in each direction
    inner = img[q + 1 : SIZE_PX - q - 1, q + 1 : SIZE_PX - q - 1]
    corners = img[[0, 0, -1, -1], [0, -1, 0, -1]]
    if float(inner[..., 3].min()) < 0.99 or float(corners[:, 3].max()) > 0.01:
        raise RenderError(
            "probe image does not show the plane: alpha inside"
            f" {float(inner[..., 3].min()):.3f} (expected 1), in the corners"
            f" {float(corners[:, 3].max()):.3f} (expected 0)"
        )
    colour = inner[..., :3].reshape(-1, 3)
    error = float(np.abs(colour - np.asarray(EMISSION)).max())
    if error > COLOUR_TOLERANCE:
        raise RenderError(
            f"probe image has the wrong colour: mean {colour.mean(axis=0).round(3).tolist()},"
            f" expected {list(EMISSION)} (largest error {error:.3f})"
        )


def _devices_of(kind: str) -> list[str]:
    """Names of the devices of ``kind`` (CPU, CUDA, OPTIX) that Cycles lists now."""
    import bpy

    prefs = bpy.context.preferences.addons["cycles"].preferences
    if kind != "CPU":
        try:
            prefs.compute_device_type = kind
        except TypeError:  # a backend this Blender was built without
            return []
    prefs.refresh_devices()
    return [d.name for d in prefs.devices if d.type == kind]


def run_probe(device: str, gpu: int | None, threads: int, report: dict[str, Any]) -> None:
    """Build, select, render and check; fills ``report`` as it goes, raises on failure."""
    import bpy

    from blender_jobs.render import RenderError, render_layer, select_device
    from farm.contract import DeviceSettings

    report["blender"] = bpy.app.version_string
    settings = DeviceSettings(device=device, gpu_index=gpu, threads=threads)
    scene = _build_scene()
    _configure(scene)
    # Listed first, so that a failed selection still reports what Cycles does see.
    report["devices"] = _devices_of(settings.device.value.upper())
    report["device"] = select_device(scene, settings)
    with tempfile.TemporaryDirectory(prefix="farm-probe-") as tmp:
        path = Path(tmp) / "probe.exr"
        t0 = time.perf_counter()
        render_layer(scene, bpy.context.view_layer.name, path, denoise=False)
        report["render_seconds"] = round(time.perf_counter() - t0, 3)
        image = bpy.data.images.load(str(path))
        try:
            w, h = image.size
            if (w, h) != (SIZE_PX, SIZE_PX):
                raise RenderError(f"probe image is {w}x{h}, expected {SIZE_PX}x{SIZE_PX}")
            import numpy as np

            pixels = np.empty(w * h * 4, dtype=np.float32)
            image.pixels.foreach_get(pixels)
        finally:
            bpy.data.images.remove(image)
    check_pixels(pixels)


def main(argv: list[str]) -> int:
    started = time.perf_counter()
    args = parse_args(argv)  # exits 2 with argparse's message on bad arguments
    requested = args.device + ("" if args.gpu is None else f":{args.gpu}")
    report: dict[str, Any] = {
        "ok": False,
        "requested": requested,
        "device": None,
        "devices": [],
        "seconds": 0.0,
        "render_seconds": None,
        "blender": None,
        "error": None,
    }
    code = EXIT_FAILED
    try:
        from pydantic import ValidationError

        from farm.errors import SettingsError

        try:
            from blender_jobs.threads import import_bpy

            import_bpy()  # under the worker's thread cap, as its jobs will
            from blender_jobs.render import DeviceUnavailable

            run_probe(args.device, args.gpu, args.threads, report)
            report["ok"] = True
            code = EXIT_OK
        except DeviceUnavailable as exc:
            report["error"] = str(exc)
        except (SettingsError, ValidationError) as exc:  # e.g. --gpu with --device cpu
            report["error"] = f"bad probe arguments: {exc}"
            code = EXIT_BAD_INPUT
    except Exception as exc:  # RenderError, an unimportable bpy, a bug: all a failed probe
        print(traceback.format_exc(), file=sys.stderr)
        report["error"] = f"{type(exc).__name__}: {exc}"
    if not report["ok"] and report["device"] is not None:
        report["error"] = f"{report['device']}: {report['error']}"
    report["seconds"] = round(time.perf_counter() - started, 3)
    emit(report)
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
