"""The scene around one subject: the bed, the blanket, its cloth and the light.

Every number the paper leaves open (fall-off threshold, bed distance, blanket size and
start distance) is a field of :class:`SceneSettings` with a documented default, and is
recorded in each video's ``meta.json`` through the spec.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from farm.contract.model import FrozenModel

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

FabricName = Literal["sheet", "blanket", "duvet"]
#: A limb a ``varied`` blanket may leave lying on top of it (farm.scene.body_parts;
#: arms only: farm.scene.blanket_draw.ARM_ON_TOP_CHANCE says why).
LimbName = Literal["left_arm", "right_arm"]


class Fabric(FrozenModel):
    """A fabric in physical units; :func:`farm.scene.fabric.solver_settings` turns it
    into Blender's per-vertex and per-spring numbers for a blanket's size and grid.

    Blender's cloth is a mass-spring system: each vertex weighs ``mass`` and feels an
    air drag of ``0.01 * air_damping`` N per m/s; a spring's stiffness is its setting
    divided by the mean spring length (bending: by 20 times it). So the per-area
    quantities below stay the same on any grid when the mass and drag scale with the
    area per vertex and the stiffnesses with the spacing.
    """

    name: str = Field(description="The preset's name (sheet, blanket, duvet).")
    areal_density_kg_m2: float = Field(
        gt=0, description="Mass per area (sheet ~0.15, blanket 0.3-0.6, duvet 1-1.5 kg/m2)."
    )
    bending_rigidity_n_m: float = Field(
        ge=0,
        description=(
            "Bending rigidity per width (N m): its bending length (B / (rho g))^(1/3) is"
            " the curl a hanging edge keeps (a sheet ~1.5 cm, a duvet ~8 cm)."
        ),
    )
    stretch_n_m: float = Field(
        gt=0, description="In-plane stretch modulus (N/m): Blender's tension and compression."
    )
    thickness_m: float = Field(
        gt=0, description="Gap it rests at over the colliders: Blender's collision distance."
    )
    air_drag_n_s_m3: float = Field(
        ge=0, description="Air drag per area (N s/m3): the flat fabric falls at rho g / drag."
    )


#: The fabrics a blanket can be made of. Densities from the issue's ranges; bending
#: rigidities of the order Kawabata's bending tester gives (cotton sheeting ~0.05 gf
#: cm2/cm, fleece ~0.5; a quilted duvet tens of times more); drag set so the flat sheet
#: falls at about its quadratic-drag terminal speed (sqrt(2 rho g / (1.2 * 1.2))), the
#: blanket and the duvet at 1.5-1.8 m/s: with less, a duvet's corner hanging off a
#: walker's legs swung at 0.15-0.4 m/s for the whole settle cap (measured, grid 30; the
#: drag damps a swing at drag / density per second).
#: name, kg/m2, bending rigidity (N m), stretch (N/m), thickness (m), drag (N s/m3).
_FABRIC_TABLE = (
    ("sheet", 0.15, 5e-6, 800.0, 0.002, 1.0),
    ("blanket", 0.45, 8e-5, 1500.0, 0.01, 2.5),
    ("duvet", 1.25, 5e-3, 2500.0, 0.04, 8.0),
)
FABRICS: dict[str, Fabric] = {
    row[0]: Fabric.model_validate(dict(zip(Fabric.model_fields, row, strict=True)))
    for row in _FABRIC_TABLE
}


class ClothSettings(FrozenModel):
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
    fabric: Literal["paper", "sheet", "blanket", "duvet"] = Field(
        "paper",
        description=(
            "``paper``: the per-vertex settings above, as the paper's. A fabric of physical"
            " units (farm.contract.FABRICS: sheet, blanket, duvet) replaces ``mass_kg``,"
            " ``bending_stiffness``, ``air_damping``, Blender's tension, compression and"
            " shear and ``collision_distance_m`` with its own, derived from its areal"
            " density and the blanket's size and grid (farm.scene.fabric.solver_settings),"
            " so the drape does not change with the grid. The ``varied`` blanket draws"
            " one per video where this is ``paper``."
        ),
    )


class BlanketPlacement(FrozenModel):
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
    rotation_deg: float = Field(
        0.0,
        ge=-90,
        le=90,
        description=(
            "Rotation of the blanket in the bed's plane about its centre, counter-clockwise"
            " seen from the camera (0: its length along the bed's up axis)."
        ),
    )
    draw: Literal["fixed", "varied"] = Field(
        "fixed",
        description=(
            "``fixed``: this size and place for every video. ``varied``: per video, from"
            " its seed, the size, the upper edge (thighs to chest), a rotation in the bed's"
            " plane, an offset to one side, the drop height and the fabric"
            " (farm.scene.blanket_draw.draw_blanket; the draw is in meta.json,"
            " result.blanket_draw); the fields above are then the draw's centre only."
        ),
    )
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
    # Per video, from its seed: size, upper edge, rotation, side offset, drop and fabric.
    "varied": BlanketPlacement(draw="varied"),
}


class BlanketDraw(FrozenModel):
    """What a ``varied`` blanket drew for one video (``meta.json``: result.blanket_draw).

    ``placement`` and ``fabric`` are what the scene was built with; the rest are the
    draws in the units they were drawn in.
    """

    placement: BlanketPlacement
    fabric: FabricName
    upper_edge: float = Field(
        description="Middle of the blanket's upper edge, as a fraction of the body's"
        " extent along the bed's up axis from its lower end (feet ~0, head ~1)."
    )
    lower_edge: float | None = Field(
        None,
        description="Middle of the lower edge, in the same units (below 0: past the feet),"
        " where the blanket has it (the drawn edge, moved where the length is bounded)."
        " None: a draw from before it was drawn.",
    )
    offset_m: float = Field(description="Sideways offset of the centre along the bed's right.")
    limbs_over: tuple[LimbName, ...] = Field(
        (),
        description="The limbs lying on top of the blanket: the cloth does not collide with"
        " them (it falls through to the body and the bed below), and they are held out"
        " like the rest of the body, so they show in front of it (farm.scene.body_parts).",
    )
    limbs_behind: tuple[LimbName, ...] = Field(
        (),
        description="Limbs the draw would have put on top that the rest of the body hides"
        " from the camera in the start pose (the far arm of a person seen from the side):"
        " they stay under the blanket (farm.scene.body_parts.limbs_behind_body).",
    )
    body_extent_m: tuple[float, float] = Field(
        description="The start pose's extent along the bed's right and up axes."
    )
    bed_size_m: tuple[float, float] | None = Field(
        None,
        description="The bed's size across and along the body (metres): drawn from a"
        " hospital bed's to a wide single's, and made larger where the body reaches further"
        " over the video (``body_reach_m``), so a blanket wider or longer than the bed"
        " hangs over its edges. None: a draw from before beds were drawn (the scene's"
        " ``bed_size_m``).",
    )
    bed_height_m: float | None = Field(
        None,
        description="How high the mattress's top is above the floor (metres): the bed is a"
        " box this deep on a floor that reaches past any blanket hanging over its edges."
        " None: no floor (a draw from before beds were drawn).",
    )
    body_reach_m: tuple[float, float] | None = Field(
        None,
        description="How far the body reaches from the middle of its start pose over the"
        " video, along the bed's right and up axes (the bed covers that).",
    )


class SceneSettings(FrozenModel):
    """The scene around one subject (paper, section Positioning)."""

    bed_axes: Literal["camera_ray", "camera_axes", "body_axis"] = Field(
        "body_axis",
        description=(
            "How the paper's axes at the farthest vertex are read (farm.scene.geometry.bed_axes):"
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
            " share of the subject's torso and leg joints (farm.scene.geometry.TORSO_LEG_JOINTS,"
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
            " strength x0.6-1.4, the grey world's fill x0.6-1.8): farm.scene.scene_plan."
            "draw_look. The colour of a seed is the same with either; the simulation is too,"
            " so the variants of one simulation (--variants) differ in their whole look."
        ),
    )

    @classmethod
    def preset(cls, name: str) -> SceneSettings:
        """The paper's scene, the full-body variant the paper's discussion asks for, or
        the varied blanket drawn per video."""
        if name not in BLANKET_PRESETS:
            raise ValueError(
                f"unknown blanket preset {name!r}; expected one of {list(BLANKET_PRESETS)}"
            )
        return cls(blanket=BLANKET_PRESETS[name])
