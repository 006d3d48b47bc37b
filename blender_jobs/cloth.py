"""The blanket: a plane of grid x grid rectangles simulated as cloth (paper).

Modifier stack: Cloth first, then a Subdivision Surface that is active only for
rendering (viewport levels 0). The simulation and the per-frame checks therefore see
the cloth's own (grid + 1)^2 vertices in the viewport depsgraph, while Cycles renders
the smoothed surface. The subdivision never feeds back into the simulation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import bpy
import numpy as np

from blender_jobs.scene import to_matrix
from farm.contract import BlanketPlacement, ClothSettings
from farm.scene import geometry
from farm.scene.fabric import cloth_solver
from farm.scene.scene_plan import PLAIN, FabricPattern

#: The blanket's UV map: (0, 0) to (1, 1) over the flat grid, fixed per vertex, so a
#: pattern read through it is woven into the cloth (it folds and moves with the fabric;
#: generated or object coordinates would slide, since a posed blanket's mesh is rewritten).
UV_MAP = "UVMap"
#: Heather: contrast of the noise's spread around its middle (Blender's noise clusters
#: near 0.5), and its octaves.
HEATHER_CONTRAST = 3.0
HEATHER_DETAIL = 3.0
#: Blender's cloth settings a fabric sets, by the field of its SolverCloth.
SOLVER_SETTINGS = {
    "mass": "mass_kg",
    "bending_stiffness": "bending_stiffness",
    "air_damping": "air_damping",
    "tension_stiffness": "tension_stiffness",
    "compression_stiffness": "compression_stiffness",
    "shear_stiffness": "shear_stiffness",
    "tension_damping": "tension_damping",
    "compression_damping": "compression_damping",
    "shear_damping": "shear_damping",
    "bending_damping": "bending_damping",
}


@dataclass
class Blanket:
    obj: bpy.types.Object
    edges: np.ndarray  # (E, 2) vertex pairs of the cloth grid
    rest_lengths: np.ndarray  # (E,) metres
    n_vertices: int
    triangles: np.ndarray  # (2Q, 3) the grid's quads split in two (occlusion tests)


def blanket_material(
    color: tuple[float, float, float],
    fabric: FabricPattern = PLAIN,
    size_m: tuple[float, float] = (1.0, 1.0),
) -> bpy.types.Material:
    """Principled BSDF (Blender's default shader) in the video's colour, and for a
    patterned ``fabric`` its pattern into Base Color (:func:`_pattern_color`).

    ``size_m`` is the flat blanket's (width, length): the pattern is laid out in metres
    of it through the UV map. Only the colour depends on the pattern, never the alpha:
    the shader stays opaque, so the blanket's mask is its geometry alone. A plain fabric
    builds exactly the paper's material (no other node).
    """
    mat = bpy.data.materials.new("Blanket")
    mat.use_nodes = True
    bsdf = mat.node_tree.nodes.get("Principled BSDF")
    if bsdf is None:  # pragma: no cover - every Blender since 2.8 creates it
        raise RuntimeError("Blender did not create a Principled BSDF node")
    bsdf.inputs["Base Color"].default_value = (*color, 1.0)
    mat.diffuse_color = (*color, 1.0)
    if fabric.kind != "plain":
        out = _pattern_color(mat.node_tree, color, fabric, size_m)
        mat.node_tree.links.new(out, bsdf.inputs["Base Color"])
    return mat


def _pattern_color(
    tree: bpy.types.NodeTree,
    color: tuple[float, float, float],
    fabric: FabricPattern,
    size_m: tuple[float, float],
) -> bpy.types.NodeSocket:
    """The colour socket of ``fabric``'s pattern: the ground ``color`` mixed with the
    second colour by a factor built from Math nodes over the UVs in repeats (so the
    stripe widths are exact; Cycles' pixel filter antialiases the edges).

    stripes: 1 where ``fract(t) < duty`` along one blanket axis; checks (gingham): the
    mean of two such stripe sets crossed, at half duty (ground, half tone, second colour);
    heather: Blender's noise texture, its contrast raised around its middle.
    """
    nodes, links = tree.nodes, tree.links
    uv = nodes.new("ShaderNodeUVMap")
    uv.uv_map = UV_MAP
    mapping = nodes.new("ShaderNodeMapping")
    # UV (0..1) -> repeats of the pattern along the blanket's width and length.
    mapping.inputs["Scale"].default_value = (
        size_m[0] * fabric.per_m,
        size_m[1] * fabric.per_m,
        1.0,
    )
    links.new(uv.outputs["UV"], mapping.inputs["Vector"])

    def op(name: str, a: bpy.types.NodeSocket | float, b: float | None = None) -> Any:
        """A Math node ``name`` of a socket or number and a number; its output socket."""
        node = nodes.new("ShaderNodeMath")
        node.operation = name
        for i, v in enumerate((a, b)):
            if v is None:
                continue
            if isinstance(v, float | int):
                node.inputs[i].default_value = float(v)
            else:
                links.new(v, node.inputs[i])
        return node.outputs["Value"]

    if fabric.kind == "heather":
        noise = nodes.new("ShaderNodeTexNoise")
        noise.inputs["Scale"].default_value = 1.0  # the mapping has the scale
        noise.inputs["Detail"].default_value = HEATHER_DETAIL
        links.new(mapping.outputs["Vector"], noise.inputs["Vector"])
        centred = op("SUBTRACT", noise.outputs["Fac"], 0.5)
        factor = op("MULTIPLY_ADD", centred, HEATHER_CONTRAST)
        factor.node.inputs[2].default_value = 0.5
        factor.node.use_clamp = True
    else:
        split = nodes.new("ShaderNodeSeparateXYZ")
        links.new(mapping.outputs["Vector"], split.inputs["Vector"])

        def stripes(axis: str, duty: float) -> bpy.types.NodeSocket:
            return op("LESS_THAN", op("FRACT", split.outputs[axis]), duty)

        if fabric.kind == "stripes":
            factor = stripes("X" if fabric.axis == "width" else "Y", fabric.duty)
        elif fabric.kind == "checks":
            both = op("ADD", stripes("X", 0.5))
            links.new(stripes("Y", 0.5), both.node.inputs[1])
            factor = op("MULTIPLY", both, 0.5)
        else:  # pragma: no cover - FabricKind is closed
            raise ValueError(f"unknown fabric pattern {fabric.kind!r}")

    mix = nodes.new("ShaderNodeMix")
    mix.data_type = "RGBA"
    _socket(mix.inputs, "A_Color").default_value = (*color, 1.0)
    _socket(mix.inputs, "B_Color").default_value = (*fabric.second_color, 1.0)
    links.new(factor, _socket(mix.inputs, "Factor_Float"))
    return _socket(mix.outputs, "Result_Color")


def _socket(sockets: bpy.types.bpy_prop_collection, identifier: str) -> bpy.types.NodeSocket:
    """A socket by identifier: the Mix node has one A, B and Result per data type, all
    named alike, so only the identifier picks the colour ones."""
    for sock in sockets:
        if sock.identifier == identifier:
            return sock
    raise KeyError(f"no socket {identifier!r}")  # pragma: no cover - Blender 3.4 and later


def _blanket_object(
    collection: bpy.types.Collection,
    placement: BlanketPlacement,
    cloth: ClothSettings,
    color: tuple[float, float, float],
    fabric: FabricPattern = PLAIN,
) -> tuple[bpy.types.Object, np.ndarray, np.ndarray]:
    """The blanket's grid mesh in its colour and fabric, linked at the origin: (object,
    vertices, quads). Both kinds of blanket start from it.

    Only a patterned fabric gets the UV map it is read through: a plain blanket stays
    the mesh every earlier video was rendered with (a UV layer alone moves a few pixels
    of a Cycles render by a level or two, measured), so the default look renders the
    same pixels as before the look existed.
    """
    verts, quads = geometry.grid_plane(cloth.grid, placement.width_m, placement.length_m)
    me = bpy.data.meshes.new("Blanket")
    me.from_pydata(verts.tolist(), [], quads.tolist())
    me.polygons.foreach_set("use_smooth", np.ones(len(me.polygons), dtype=bool))
    if fabric.kind != "plain":
        _add_uv_map(me, verts, placement)
    me.update()
    size = (placement.width_m, placement.length_m)
    me.materials.append(blanket_material(color, fabric, size))
    obj = bpy.data.objects.new("Blanket", me)
    collection.objects.link(obj)
    return obj, verts, quads


def _add_uv_map(me: bpy.types.Mesh, verts: np.ndarray, placement: BlanketPlacement) -> None:
    """:data:`UV_MAP`: each vertex's place on the flat grid, 0..1 across its width and
    length (per face corner, as Blender keeps UVs; the same for every corner of a vertex,
    so the pattern has no seams)."""
    uv = np.column_stack(
        [verts[:, 0] / placement.width_m + 0.5, verts[:, 1] / placement.length_m + 0.5]
    )
    corners = np.empty(len(me.loops), dtype=np.int64)
    me.loops.foreach_get("vertex_index", corners)
    layer = me.uv_layers.new(name=UV_MAP)
    layer.data.foreach_set("uv", np.ascontiguousarray(uv[corners], dtype=np.float32).ravel())


def _render_subdivision(obj: bpy.types.Object, cloth: ClothSettings) -> None:
    """The Subdivision Surface that only Cycles sees (viewport levels 0)."""
    sub = obj.modifiers.new("RenderSubdivision", "SUBSURF")
    sub.levels = 0
    sub.render_levels = cloth.render_subdivision
    sub.show_viewport = False  # belt and braces: the checks read the cloth mesh only


def _blanket(obj: bpy.types.Object, verts: np.ndarray, quads: np.ndarray) -> Blanket:
    edges = geometry.quad_edges(quads)
    rest = np.linalg.norm(verts[edges[:, 0]] - verts[edges[:, 1]], axis=1)
    return Blanket(
        obj=obj,
        edges=edges,
        rest_lengths=rest,
        n_vertices=len(verts),
        triangles=geometry.quad_triangles(quads),
    )


def add_blanket(
    collection: bpy.types.Collection,
    matrix: np.ndarray,
    placement: BlanketPlacement,
    cloth: ClothSettings,
    n_frames: int,
    color: tuple[float, float, float],
    fabric: FabricPattern = PLAIN,
) -> Blanket:
    """The blanket plane at ``matrix`` with the paper's cloth settings, or with those
    of ``cloth.fabric`` for this blanket's size and grid (:mod:`farm.scene.fabric`)."""
    obj, verts, quads = _blanket_object(collection, placement, cloth, color, fabric)
    obj.matrix_world = to_matrix(matrix)

    mod = obj.modifiers.new("Cloth", "CLOTH")
    s = mod.settings
    s.quality = cloth.quality_steps
    solver = cloth_solver(cloth, placement)
    if solver is None:  # the paper's per-vertex settings
        s.mass = cloth.mass_kg
        s.bending_stiffness = cloth.bending_stiffness
        s.air_damping = cloth.air_damping
    else:  # a fabric in physical units, spread over this grid
        for setting, field in SOLVER_SETTINGS.items():
            setattr(s, setting, getattr(solver, field))
    s.effector_weights.gravity = 1.0  # scene gravity, set perpendicular to the bed
    c = mod.collision_settings
    c.use_collision = True
    c.collision_quality = cloth.collision_steps
    c.distance_min = cloth.collision_distance_m if solver is None else solver.collision_distance_m
    c.use_self_collision = cloth.self_collision
    cache = mod.point_cache
    cache.frame_start = 1
    cache.frame_end = max(1, n_frames)

    set_collider_settings(cloth.body_friction, cloth.collider_thickness_m)
    _render_subdivision(obj, cloth)
    return _blanket(obj, verts, quads)


def add_posed_blanket(
    collection: bpy.types.Collection,
    placement: BlanketPlacement,
    cloth: ClothSettings,
    color: tuple[float, float, float],
    fabric: FabricPattern = PLAIN,
) -> Blanket:
    """The blanket of a render from a cloth track: the same grid, UVs, material and
    render-only subdivision as :func:`add_blanket`, at the world origin and without a
    cloth modifier; :func:`set_blanket_vertices` poses it at each frame. Subdivision is
    affine-invariant, so the rendered surface is the one the simulated object had."""
    obj, verts, quads = _blanket_object(collection, placement, cloth, color, fabric)
    _render_subdivision(obj, cloth)
    return _blanket(obj, verts, quads)


def set_blanket_vertices(blanket: Blanket, world: np.ndarray) -> None:
    """Pose a blanket of :func:`add_posed_blanket` (at the origin: local is world)."""
    me = blanket.obj.data
    if world.shape != (blanket.n_vertices, 3):
        raise ValueError(f"expected {blanket.n_vertices} cloth vertices, got {world.shape}")
    me.vertices.foreach_set("co", np.ascontiguousarray(world, dtype=np.float32).ravel())
    me.update()


def set_collider_settings(friction: float, thickness_m: float) -> None:
    """The cloth friction and outer thickness of every collider (body, bed) in the scene.

    Blender keeps what the cloth feels on the collider's collision settings, not on
    the cloth, so they are set here, where the cloth settings are applied.
    """
    for obj in bpy.data.objects:
        if any(m.type == "COLLISION" for m in obj.modifiers):
            obj.collision.cloth_friction = friction
            obj.collision.thickness_outer = thickness_m


def cloth_world_vertices(blanket: Blanket) -> np.ndarray:
    """The simulated cloth vertices of the current frame, in world coordinates.

    Read from the evaluated (viewport) depsgraph, where the render-only subdivision is
    off, so these are exactly the simulated grid vertices.
    """
    depsgraph = bpy.context.evaluated_depsgraph_get()
    ev = blanket.obj.evaluated_get(depsgraph)
    mesh = ev.data
    n = len(mesh.vertices)
    if n != blanket.n_vertices:
        raise RuntimeError(
            f"evaluated blanket has {n} vertices, expected the cloth grid's"
            f" {blanket.n_vertices}: the subdivision leaked into the viewport evaluation"
        )
    co = np.empty(n * 3, dtype=np.float64)
    mesh.vertices.foreach_get("co", co)
    M = np.array(ev.matrix_world, dtype=np.float64)
    return co.reshape(n, 3) @ M[:3, :3].T + M[:3, 3]
