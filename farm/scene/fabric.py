"""A fabric's physical units as Blender's cloth settings, for one blanket's size and grid.

Blender's cloth is a mass-spring system on the grid's vertices (Blender source,
``SIM_mass_spring.cc``): each vertex weighs the cloth's ``mass`` (so the issue's 75 x 75
blanket at the default 0.3 kg weighs 1.7 t), feels an air drag of ``0.01 *
air_damping`` newtons per m/s, and a spring pulls with its setting divided by the
mean spring length ``h`` (a bending spring: by ``20 h``). A fabric of
:data:`farm.contract.FABRICS` is given per area instead, and :func:`solver_settings`
spreads it over the grid:

- mass per vertex = areal density x blanket area / vertex count;
- air damping = 100 x drag per area x area per vertex;
- tension and compression = stretch modulus x h; shear a third of it (Blender's
  defaults' ratio, 5 to 15);
- bending = 20 x bending rigidity x h;
- collision distance = the fabric's thickness.

Then a finer grid puts lighter vertices on shorter, proportionally softer springs, and
the blanket's weight, drag, stretch and bending per area are the same on any grid.
"""

from __future__ import annotations

from dataclasses import dataclass

from farm.contract import FABRICS, BlanketPlacement, ClothSettings, Fabric

#: Blender's own ratio of shear to tension stiffness (5 to 15).
SHEAR_PER_TENSION = 1.0 / 3.0
#: Blender's drag is ``0.01 * air_damping`` N per m/s on each vertex.
DRAG_PER_AIR_DAMPING = 0.01
#: A bending spring's stiffness is its setting over 20 times the mean spring length.
BENDING_SPRING_FACTOR = 20.0


@dataclass(frozen=True)
class SolverCloth:
    """The Blender cloth settings of one fabric on one blanket grid."""

    fabric: str
    mass_kg: float  # per vertex
    air_damping: float
    tension_stiffness: float
    compression_stiffness: float
    shear_stiffness: float
    bending_stiffness: float
    collision_distance_m: float
    spacing_m: float  # mean structural spring length
    total_mass_kg: float


def grid_spacing(grid: int, width_m: float, length_m: float) -> float:
    """Mean rest length of the grid's structural springs: as many run across as along."""
    return (width_m + length_m) / (2.0 * grid)


def solver_settings(fabric: Fabric, width_m: float, length_m: float, grid: int) -> SolverCloth:
    """Blender's per-vertex and per-spring numbers for ``fabric`` on a ``width_m`` x
    ``length_m`` blanket of ``grid`` x ``grid`` rectangles (see the module docstring)."""
    area = width_m * length_m
    n_vertices = (grid + 1) ** 2
    per_vertex = area / n_vertices
    h = grid_spacing(grid, width_m, length_m)
    tension = fabric.stretch_n_m * h
    return SolverCloth(
        fabric=fabric.name,
        mass_kg=fabric.areal_density_kg_m2 * per_vertex,
        air_damping=fabric.air_drag_n_s_m3 * per_vertex / DRAG_PER_AIR_DAMPING,
        tension_stiffness=tension,
        compression_stiffness=tension,
        shear_stiffness=tension * SHEAR_PER_TENSION,
        bending_stiffness=BENDING_SPRING_FACTOR * fabric.bending_rigidity_n_m * h,
        collision_distance_m=fabric.thickness_m,
        spacing_m=h,
        total_mass_kg=fabric.areal_density_kg_m2 * area,
    )


def cloth_solver(cloth: ClothSettings, placement: BlanketPlacement) -> SolverCloth | None:
    """The solver settings of ``cloth``'s fabric on ``placement``'s blanket; None when
    the cloth's fabric is ``paper`` (its per-vertex settings apply as they are)."""
    if cloth.fabric == "paper":
        return None
    return solver_settings(FABRICS[cloth.fabric], placement.width_m, placement.length_m, cloth.grid)


def bending_length_m(fabric: Fabric, g_m_s2: float = 9.81) -> float:
    """The fabric's bending length (B / (rho g))^(1/3): how far an edge juts out flat
    before it bends down under its own weight, half of Peirce's cantilever overhang."""
    return float((fabric.bending_rigidity_n_m / (fabric.areal_density_kg_m2 * g_m_s2)) ** (1 / 3))


def terminal_speed_m_s(fabric: Fabric, g_m_s2: float = 9.81) -> float:
    """The speed the flat fabric falls at in the solver's linear drag: rho g / drag."""
    if fabric.air_drag_n_s_m3 == 0:
        return float("inf")
    return fabric.areal_density_kg_m2 * g_m_s2 / fabric.air_drag_n_s_m3
