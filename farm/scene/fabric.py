"""A fabric's physical units as Blender's cloth settings, for one blanket's size and grid.

Blender's cloth (``SIM_mass_spring.cc``, ``implicit_blender.cc``) is a mass-spring
system on the grid's vertices, integrated implicitly in steps of ``1 / quality`` of a
frame. Its units, as read in that source (Blender 4.x/5.0; the settings' names are the
Python API's):

- **time**: one solver unit per frame at speed multiplier 1, whatever the frame rate,
  and the scene's gravity enters scaled by 0.001, so a solver unit is
  ``sqrt(0.001) s`` (31.6 ms; at 30 fps the cloth falls at 0.9 g): stiffnesses in N/m
  are ``0.001 *`` theirs in SI, drag coefficients in N s/m ``0.0316 *`` theirs;
- **mass**: ``mass`` kg on each vertex (the issue's 75 x 75 blanket at the default 0.3
  kg weighs 1.7 t);
- **air drag**: ``0.01 * air_damping`` times the vertex velocity, on each vertex;
- **stretch**: a structural spring pulls with ``tension_stiffness`` (``compression``,
  ``shear``) divided by the mean spring length ``h``;
- **bending**: with Blender's default ``ANGULAR`` model, each edge is a hinge that
  pushes its two faces with ``0.1 * bending_stiffness * e`` times its bend angle (``e``
  the edge's rest length), a lever of about ``h / 2``: a bending rigidity ``B`` (N m) is
  that when the setting is ``20 * B / h**2`` (in solver units). (The ``LINEAR`` model,
  where a bending spring's setting is divided by ``20 h``, is not the default.)
- **damping**: the springs' ``*_damping`` act along each spring, in N s/m (solver
  units), implicitly; the hinges' ``bending_damping`` is explicit (not in the solver's
  Jacobian), so it must stay well below ``2 * mass / dt``: at Blender's 0.5 and a light
  fabric's grams per vertex, a sheet blows up in its first frame, and short of that it
  jitters for ever (the "never at rest" of the first fabrics).

A fabric of :data:`farm.contract.FABRICS` is given per area instead, and
:func:`solver_settings` spreads it over the grid:

- mass per vertex = areal density x blanket area / vertex count;
- air damping = drag per area x area per vertex x 0.0316 / 0.01;
- tension and compression = 0.001 x stretch modulus x h; shear a third of it (Blender's
  defaults' ratio, 5 to 15);
- bending = 20 x 0.001 x bending rigidity / h^2;
- the springs' damping: the stiffness times :data:`STRETCH_DAMPING_TIME` (a
  Kelvin-Voigt fabric, the same on any grid); the hinges': the vertex mass times
  Blender's own ratio (0.5 per 0.3 kg), explicit-stable on any grid;
- collision distance = the fabric's thickness.

Then a finer grid puts lighter vertices on shorter springs and stiffer hinges, and the
blanket's weight, drag, stretch and bending per area are the same on any grid.
"""

from __future__ import annotations

from dataclasses import dataclass

from farm.contract import FABRICS, BlanketPlacement, ClothSettings, Fabric

#: Blender's own ratio of shear to tension stiffness (5 to 15).
SHEAR_PER_TENSION = 1.0 / 3.0
#: Blender's drag is ``0.01 * air_damping`` times the velocity on each vertex.
DRAG_PER_AIR_DAMPING = 0.01
#: The solver's unit of time in seconds: gravity enters it scaled by 0.001.
SOLVER_TIME_S = 0.001**0.5
#: A hinge's force per radian is ``0.1 * bending * e`` at a lever of ``h / 2``; a
#: rigidity ``B`` is a moment of ``B e / h`` per radian: ``bending = 20 B / h^2``.
HINGE_FACTOR = 20.0
#: The springs' damping over their stiffness, solver units (1.6 ms): the fabric's
#: stretch relaxes this fast. Blender's defaults (5 on 15 / h) are ten times slower,
#: which on grams per vertex leaves the solver's velocities noisy for ever.
STRETCH_DAMPING_TIME = 0.05
#: Blender's default hinge damping per vertex mass (0.5 on 0.3 kg), per solver unit.
BENDING_DAMPING_PER_KG = 0.5 / 0.3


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
    tension_damping: float
    compression_damping: float
    shear_damping: float
    bending_damping: float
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
    tension = fabric.stretch_n_m * SOLVER_TIME_S**2 * h
    mass = fabric.areal_density_kg_m2 * per_vertex
    damping = STRETCH_DAMPING_TIME * tension / h
    return SolverCloth(
        fabric=fabric.name,
        mass_kg=mass,
        air_damping=fabric.air_drag_n_s_m3 * per_vertex * SOLVER_TIME_S / DRAG_PER_AIR_DAMPING,
        tension_stiffness=tension,
        compression_stiffness=tension,
        shear_stiffness=tension * SHEAR_PER_TENSION,
        bending_stiffness=HINGE_FACTOR * fabric.bending_rigidity_n_m * SOLVER_TIME_S**2 / h**2,
        tension_damping=damping,
        compression_damping=damping,
        shear_damping=damping * SHEAR_PER_TENSION,
        bending_damping=BENDING_DAMPING_PER_KG * mass,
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
