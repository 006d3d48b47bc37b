"""The subject's body (animated collider), the bed (static collider) and the
sequence's other subjects (animated, held out, no collision).

The body follows the ground truth through a Mesh Cache modifier reading a PC2 file:
Blender reads one frame of vertex positions from the file at each frame change, the
mesh data itself never changes (so the cloth's point cache is never invalidated),
and the collision modifier sees the body's motion between frames. A shape-key
variant (one key per frame, keyed on and off) is kept for comparison: it loads every
frame into the .blend's memory up front and evaluates slower (see bench/).
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import bpy
import numpy as np

from blender_jobs.scene import to_matrix
from farm.scene.body_parts import LimbsOnTop

PC2_MAGIC = b"POINTCACHE2\0"
PC2_FILE = "body.pc2"
#: The point cache of the collider of limbs on top of the blanket (see :func:`add_body`).
LIMBS_PC2_FILE = "limbs.pc2"
#: Point caches of the other subjects' held-out bodies (see :func:`add_other_body`).
OTHER_PC2_FILE = "other_{index}.pc2"


def write_pc2(path: Path, frames: np.ndarray) -> None:
    """PC2 point cache: 32-byte header, then float32 xyz per vertex per frame.

    Written beside and renamed into place: Blender's Mesh Cache modifier opens the
    file at every frame change, so a rewritten timeline (see :func:`retime_body`) is
    read from the next frame on without touching any Blender data, which would mark
    the cloth's point cache outdated.
    """
    frames = np.ascontiguousarray(frames, dtype="<f4")
    n_frames, n_verts, _ = frames.shape
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as fh:
        fh.write(struct.pack("<12siiffi", PC2_MAGIC, 1, n_verts, 0.0, 1.0, n_frames))
        fh.write(frames.tobytes())
    tmp.replace(path)


def retime_body(
    work_dir: Path, vertices: np.ndarray, settle_frames: int, pc2_name: str = PC2_FILE
) -> None:
    """Start the body's motion after ``settle_frames`` instead of the planned number.

    The settle frames already simulated read the held start pose, which is the same
    in the old and the new timeline, so the simulation carries on seamlessly.
    ``pc2_name`` names the body's file: :data:`PC2_FILE` for the subject,
    :func:`other_pc2_file` for another subject's held-out body.
    """
    write_pc2(work_dir / pc2_name, body_timeline(vertices, settle_frames))


def other_pc2_file(index: int) -> str:
    """The point cache of the job's ``index``-th other subject (row of ``inputs.others``)."""
    return OTHER_PC2_FILE.format(index=index)


def body_timeline(vertices: np.ndarray, settle_frames: int) -> np.ndarray:
    """Body positions per scene frame: the start pose while the blanket settles, then
    the ground truth (scene frame ``settle_frames + 1 + k`` shows output frame ``k``)."""
    hold = np.repeat(vertices[:1], settle_frames, axis=0)
    return np.concatenate([hold, vertices], axis=0)


def _mesh(name: str, vertices: np.ndarray, faces: np.ndarray) -> bpy.types.Mesh:
    me = bpy.data.meshes.new(name)
    me.from_pydata(vertices.astype(np.float64).tolist(), [], np.asarray(faces).tolist())
    me.polygons.foreach_set("use_smooth", np.ones(len(me.polygons), dtype=bool))
    me.update()
    return me


def _emission_material(name: str) -> bpy.types.Material:
    """White emission: only seen in the silhouette layer (holdout in the main one)."""
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nodes = mat.node_tree.nodes
    nodes.clear()
    out = nodes.new("ShaderNodeOutputMaterial")
    em = nodes.new("ShaderNodeEmission")
    em.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    em.inputs["Strength"].default_value = 1.0
    mat.node_tree.links.new(em.outputs["Emission"], out.inputs["Surface"])
    return mat


def add_body(
    collection: bpy.types.Collection,
    timeline: np.ndarray,
    faces: np.ndarray,
    work_dir: Path,
    driver: str = "mesh_cache",
    *,
    limbs: LimbsOnTop | None = None,
) -> bpy.types.Object:
    """The body mesh at the origin, animated per scene frame, with a collision modifier.

    ``timeline`` holds one row of vertices per scene frame starting at frame 1. With
    ``limbs`` (limbs on top of the blanket) the body itself does not collide: two
    collision-only meshes do, the torso on the body's own point cache and the limbs on
    theirs (:data:`LIMBS_PC2_FILE`), held up while the blanket drapes.
    """
    me = _mesh("Body", timeline[0], faces)
    me.materials.append(_emission_material("BodySilhouette"))
    obj = bpy.data.objects.new("Body", me)
    collection.objects.link(obj)
    _animate(obj, timeline, work_dir / PC2_FILE, driver)
    if limbs is None:
        obj.modifiers.new("Collision", "COLLISION")
        return obj
    for name, part_timeline, part_faces, pc2 in (
        ("Torso", timeline, limbs.torso_faces, None),
        ("Limbs", limbs.timeline(timeline), limbs.limb_faces, work_dir / LIMBS_PC2_FILE),
    ):
        part = bpy.data.objects.new(name, _mesh(name, part_timeline[0], part_faces))
        collection.objects.link(part)
        # Invisible to every ray: the body renders and is held out as ever. Set before
        # the cloth exists, so the flags mark no point cache outdated.
        for ray in ("camera", "diffuse", "glossy", "transmission", "volume_scatter", "shadow"):
            setattr(part, f"visible_{ray}", False)
        shared = pc2 is None  # the torso reads the body's own file, written above
        _animate(part, part_timeline, pc2 or work_dir / PC2_FILE, driver, write=not shared)
        part.modifiers.new("Collision", "COLLISION")
    return obj


def add_other_body(
    collection: bpy.types.Collection,
    timeline: np.ndarray,
    faces: np.ndarray,
    work_dir: Path,
    index: int,
    driver: str = "mesh_cache",
) -> bpy.types.Object:
    """Another subject of the sequence: animated like the subject's body (its own PC2
    file, :func:`other_pc2_file`), but with no collision modifier, so the cloth never
    touches it (one body per video, as in the paper). Its collection is held out in
    the render, so a person in front of the blanket hides it."""
    me = _mesh(f"Other{index}", timeline[0], faces)
    obj = bpy.data.objects.new(f"Other{index}", me)
    collection.objects.link(obj)
    _animate(obj, timeline, work_dir / other_pc2_file(index), driver)
    return obj


def _animate(
    obj: bpy.types.Object, timeline: np.ndarray, path: Path, driver: str, *, write: bool = True
) -> None:
    """Make ``obj`` follow ``timeline`` (one row per scene frame from frame 1); with
    ``write=False`` the point cache at ``path`` holds it already (another object's)."""
    if driver == "mesh_cache":
        if write:
            write_pc2(path, timeline)
        mod = obj.modifiers.new("GroundTruth", "MESH_CACHE")
        mod.cache_format = "PC2"
        mod.filepath = str(path)
        mod.frame_start = 1.0  # scene frame 1 reads the file's first frame
        mod.frame_scale = 1.0
        mod.time_mode = "FRAME"
        mod.play_mode = "SCENE"
        mod.deform_mode = "OVERWRITE"
        mod.interpolation = "LINEAR"
        mod.forward_axis = "POS_Y"  # the file is in the object's own axes
        mod.up_axis = "POS_Z"
    elif driver == "shape_keys":
        _add_shape_key_animation(obj, timeline)
    else:
        raise ValueError(f"unknown body driver {driver!r}")


def _add_shape_key_animation(obj: bpy.types.Object, timeline: np.ndarray) -> None:
    """One absolute shape key per distinct frame, switched on at its frame only."""
    obj.shape_key_add(name="Basis", from_mix=False)
    first_distinct = int(np.argmax(np.any(timeline != timeline[0], axis=(1, 2)))) or len(timeline)
    for f in range(first_distinct, len(timeline)):
        key = obj.shape_key_add(name=f"f{f + 1}", from_mix=False)
        key.data.foreach_set("co", timeline[f].astype(np.float32).ravel())
        key.value = 0.0
        for frame, value in ((f, 0.0), (f + 1, 1.0), (f + 2, 0.0)):
            key.value = value
            key.keyframe_insert("value", frame=frame)
    anim = obj.data.shape_keys.animation_data
    if anim is not None and anim.action is not None:
        for fc in _fcurves(anim):
            for kp in fc.keyframe_points:
                kp.interpolation = "CONSTANT"


def _fcurves(anim: bpy.types.AnimData) -> list:
    """F-curves of an action (Blender 5 stores them in layered action channelbags)."""
    action = anim.action
    curves = list(getattr(action, "fcurves", []) or [])
    if curves:
        return curves
    for layer in getattr(action, "layers", []):
        for strip in layer.strips:
            for bag in strip.channelbags:
                curves.extend(bag.fcurves)
    return curves


def add_bed(
    collection: bpy.types.Collection,
    matrix: np.ndarray,
    size: tuple[float, float, float],
    name: str = "Bed",
) -> bpy.types.Object:
    """A cuboid bed (right x up x thickness) with a collision modifier (also the floor
    under a drawn bed, ``name="Floor"``).

    The faces are cut into cells of at most :data:`BED_CELL_M` (a Simple subdivision
    before the collision modifier). Blender's cloth collision misses faces metres wide
    in some orientations: with the bed as six big quads, a blanket dropped 0.8 m onto
    a bed tilted 17 degrees fell straight through it, the same drop onto the bed
    axis-aligned, or cut into 9 cm cells, came to rest (bpy 5.0.1, measured).
    """
    sx, sy, sz = (s / 2.0 for s in size)
    verts = np.array(
        [[x, y, z] for z in (-sz, sz) for y in (-sy, sy) for x in (-sx, sx)], dtype=np.float64
    )
    faces = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    me = bpy.data.meshes.new(name)
    me.from_pydata(verts.tolist(), [], faces)
    me.update()
    obj = bpy.data.objects.new(name, me)
    collection.objects.link(obj)
    obj.matrix_world = to_matrix(matrix)
    cells = obj.modifiers.new("Cells", "SUBSURF")
    cells.subdivision_type = "SIMPLE"
    cells.levels = cells.render_levels = bed_subdivision_levels(max(size))
    obj.modifiers.new("Collision", "COLLISION")
    return obj


#: Largest face of the bed's collision mesh (see :func:`add_bed`).
BED_CELL_M = 0.1


def bed_subdivision_levels(extent_m: float) -> int:
    """Simple-subdivision levels that cut ``extent_m`` into cells of at most
    :data:`BED_CELL_M` (each level halves a face)."""
    return max(0, math.ceil(math.log2(max(extent_m, BED_CELL_M) / BED_CELL_M)))
