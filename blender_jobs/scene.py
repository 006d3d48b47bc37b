"""The scene around one subject: empty scene, collections, view layers, camera, light.

Holdouts and the diagnostic renders are done with view layers rather than by
toggling object flags: changing ``is_holdout`` or ``hide_render`` on the body (a
collider) marks the cloth's point cache outdated and drops simulated frames
(measured with bpy 5.0.1), while each view layer's own collection flags leave the
simulation alone. The main layer holds the body and bed collections as holdouts,
which is exactly what ``object.is_holdout`` does for the render, and so the collection
of the sequence's other subjects (no colliders): a nearer person hides the blanket.
"""

from __future__ import annotations

import bpy
import numpy as np
from mathutils import Matrix

from farm.scene import geometry

BODY, BED, BLANKET = "Body", "Bed", "Blanket"
#: The sequence's other subjects: held out wherever the blanket is rendered, never colliders.
OTHERS = "Others"
#: View layers: the blanket with holdouts, the body's silhouette, the blanket alone.
MAIN_LAYER, SILHOUETTE_LAYER, NO_HOLDOUT_LAYER = "blanket", "silhouette", "noholdout"
#: Blender's default world colour (a factory-empty scene has no world at all).
DEFAULT_WORLD_GREY = 0.050876


def new_empty_scene() -> bpy.types.Scene:
    """Factory settings with an empty scene (no cube, camera or light)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy.context.scene


def to_matrix(M: np.ndarray) -> Matrix:
    return Matrix([list(map(float, row)) for row in np.asarray(M)])


def make_collections(scene: bpy.types.Scene) -> dict[str, bpy.types.Collection]:
    """One collection per role, so view layers can hold them out or exclude them."""
    out = {}
    for name in (BODY, BED, BLANKET, OTHERS):
        col = bpy.data.collections.new(name)
        scene.collection.children.link(col)
        out[name] = col
    return out


def setup_view_layers(
    scene: bpy.types.Scene,
    *,
    silhouette: bool,
    no_holdout: bool,
    silhouette_samples: int,
    no_holdout_samples: int,
) -> None:
    """Main layer with body, bed and other subjects held out; optional diagnostic layers:
    the subject's own silhouette, and the blanket without the subject's holdout (the
    other subjects still hold it out, so it differs from the main layer exactly where
    the subject hides the blanket)."""
    main = scene.view_layers[0]
    main.name = MAIN_LAYER
    main.layer_collection.children[BODY].holdout = True
    main.layer_collection.children[BED].holdout = True
    main.layer_collection.children[OTHERS].holdout = True
    if silhouette:
        _check_layer(scene, SILHOUETTE_LAYER, silhouette_samples, exclude=(BLANKET, BED, OTHERS))
    if no_holdout:
        _check_layer(scene, NO_HOLDOUT_LAYER, no_holdout_samples, exclude=(BODY,),
                     holdout=(BED, OTHERS))  # fmt: skip
    # The simulation runs in the window's view layer: the main one, with every collider.
    bpy.context.window.view_layer = main


def _check_layer(
    scene: bpy.types.Scene,
    name: str,
    samples: int,
    *,
    exclude: tuple[str, ...] = (),
    holdout: tuple[str, ...] = (),
) -> None:
    """A view layer rendered only to check the main one (no denoising): ``exclude``'s
    collections left out, ``holdout``'s held out."""
    layer = scene.view_layers.new(name)
    for collection in exclude:
        layer.layer_collection.children[collection].exclude = True
    for collection in holdout:
        layer.layer_collection.children[collection].holdout = True
    layer.samples = samples
    layer.cycles.use_denoising = False


def add_camera(scene: bpy.types.Scene, cam: geometry.BlenderCamera) -> bpy.types.Object:
    """A camera whose lens, sensor, shift and pixel aspect reproduce K exactly."""
    data = bpy.data.cameras.new("Camera")
    data.type = "PERSP"
    data.lens_unit = "MILLIMETERS"
    data.lens = cam.lens_mm
    data.sensor_fit = cam.sensor_fit
    data.sensor_width = cam.sensor_width_mm
    data.sensor_height = cam.sensor_height_mm
    data.shift_x = cam.shift_x
    data.shift_y = cam.shift_y
    data.clip_start = 0.01
    data.clip_end = 1000.0
    obj = bpy.data.objects.new("Camera", data)
    scene.collection.objects.link(obj)
    scene.camera = obj
    render = scene.render
    render.resolution_x = cam.resolution_x
    render.resolution_y = cam.resolution_y
    render.resolution_percentage = 100
    render.pixel_aspect_x = cam.pixel_aspect_x
    render.pixel_aspect_y = cam.pixel_aspect_y
    return obj


def set_camera_pose(obj: bpy.types.Object, R: np.ndarray, t: np.ndarray) -> None:
    """Place the camera for one frame from its OpenCV world-to-camera pose."""
    obj.matrix_world = to_matrix(geometry.camera_to_world_blender(R, t))


def add_sun(scene: bpy.types.Scene, direction: np.ndarray, strength: float) -> bpy.types.Object:
    """A sun (parallel rays) shining along ``-direction`` (``direction`` points to it):
    the plan's direction and strength (the settings', or a "varied" look's draw)."""
    data = bpy.data.lights.new("Sun", "SUN")
    data.energy = strength
    obj = bpy.data.objects.new("Sun", data)
    scene.collection.objects.link(obj)
    M = np.eye(4)
    M[:3, :3] = geometry.look_rotation(direction)
    obj.matrix_world = to_matrix(M)
    return obj


def add_world(scene: bpy.types.Scene, strength: float = 1.0) -> None:
    """Blender's default grey world, so shadowed folds are dark rather than black;
    ``strength`` scales its fill (the plan's ``world_strength``: 1 but for a "varied"
    look, which draws how bright the shade is).

    With a transparent film the world is never seen directly; it only fills light.
    """
    world = bpy.data.worlds.new("World")
    world.color = (DEFAULT_WORLD_GREY,) * 3
    world.use_nodes = True
    bg = world.node_tree.nodes.get("Background")
    if bg is not None:
        bg.inputs["Color"].default_value = (DEFAULT_WORLD_GREY,) * 3 + (1.0,)
        bg.inputs["Strength"].default_value = float(strength)
    scene.world = world


def set_timeline(scene: bpy.types.Scene, n_frames: int) -> None:
    scene.frame_start = 1
    scene.frame_end = max(1, n_frames)
    scene.render.fps = 30  # 3DPW's video rate
    scene.render.fps_base = 1.0


def evaluated_mesh(obj: bpy.types.Object) -> bpy.types.Mesh:
    """``obj``'s mesh as the current frame evaluates it (modifiers, caches applied)."""
    return obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).data
