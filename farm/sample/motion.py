"""Walking people and a moving camera for the sample sequences.

The blanket job and its checks need motion like 3DPW's: people walking (legs and
arms swinging, the root moving over the ground) seen by a hand-held camera that moves
and pans to keep them in view. Poses are SMPL axis-angle vectors (24 x 3) as a
function of time, so the same motion can be sampled at 30 Hz (video) and 60 Hz
(3DPW's ``poses_60Hz``). Cameras are world-to-camera poses in OpenCV axes (x right,
y down, z forward) in a y-up world, so upright people appear upright.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from farm.dataset.smpl_layout import N_JOINTS

FPS = 30.0


@dataclass(frozen=True)
class Walker:
    """One person's walk: where they start, which way they head, their gait."""

    start: tuple[float, float]  # (x, z) of the root on the ground at t = 0
    heading_deg: float  # walking direction, 0 = +z, 90 = +x
    speed_m_s: float = 1.15
    cadence_hz: float = 0.9  # gait cycles per second (two steps each)
    phase: float = 0.0
    arm_swing: float = 0.35

    @property
    def direction(self) -> np.ndarray:
        h = np.radians(self.heading_deg)
        return np.array([np.sin(h), 0.0, np.cos(h)])


def _rotvec(*rotations: tuple[str, np.ndarray | float], n: int) -> np.ndarray:
    """(n, 3) axis-angle of products of elementary rotations, applied right to left."""
    r = Rotation.identity(n)
    for axis, angle in rotations:
        angles = np.broadcast_to(np.asarray(angle, float), (n,))[:, None]
        r = r * Rotation.from_euler(axis, angles)
    return r.as_rotvec()


@dataclass(frozen=True)
class Stander:
    """A calm person: standing on one spot, swaying a little, arms hanging.

    The calm subjects of the sample (3DPW has many: people waiting, talking, posing)
    are where a blanket should stay on longest; they test the positioning itself
    rather than the cloth's response to a walk.
    """

    start: tuple[float, float]  # (x, z) of the root on the ground
    heading_deg: float  # which way the person faces, 0 = +z, 90 = +x
    sway_hz: float = 0.25
    sway: float = 0.03  # radians of the slow sway of the root and torso
    phase: float = 0.0

    @property
    def direction(self) -> np.ndarray:
        h = np.radians(self.heading_deg)
        return np.array([np.sin(h), 0.0, np.cos(h)])


@dataclass(frozen=True)
class Patient:
    """A person lying on their back in bed, moving as patients do: breathing, small
    slow movements of the arms and legs (a knee drawn up and let down, a hand moved to
    the chest), the head turning, and a slow turn of the whole body towards one side
    and back (a ``turn`` radians roll about the body's long axis, over the middle of
    the sequence).

    ``start`` is where the pelvis lies on the mattress, ``heading_deg`` where the head
    points (0 = -z, 90 = -x); the body lies on the mattress top ``bed_height_m`` above
    the floor (the sample puts its lowest vertex there in every frame).
    """

    start: tuple[float, float]  # (x, z) of the root over the mattress
    heading_deg: float = 0.0
    turn: float = 0.5  # radians of the roll towards the patient's left side
    turn_start_s: float = 0.25
    turn_s: float = 0.9  # how long the roll over takes, and the roll back
    hold_s: float = 0.3
    bed_height_m: float = 0.55
    phase: float = 0.0

    @property
    def direction(self) -> np.ndarray:
        h = np.radians(self.heading_deg)
        return np.array([-np.sin(h), 0.0, -np.cos(h)])


Person = Walker | Stander | Patient


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def patient_roll(patient: Patient, times: np.ndarray) -> np.ndarray:
    """The body's roll about its long axis (radians) at ``times``: over on its side and
    back, eased in and out."""
    t = np.asarray(times, float)
    up = _smoothstep((t - patient.turn_start_s) / patient.turn_s)
    back_start = patient.turn_start_s + patient.turn_s + patient.hold_s
    down = _smoothstep((t - back_start) / patient.turn_s)
    return patient.turn * (up - down)


def lying_poses(patient: Patient, times: np.ndarray) -> np.ndarray:
    """SMPL poses (N, 72) of a patient lying on their back (see :class:`Patient`)."""
    t = np.asarray(times, float)
    n = len(t)
    out = np.zeros((n, N_JOINTS, 3))
    heading = np.radians(patient.heading_deg)
    ph = patient.phase
    # Supine: the standing body (head +y, facing +z) tipped back by 90 degrees about x
    # (head to -z, face up), turned to the heading about the vertical, rolled about its
    # own long axis (local y) towards its side.
    out[:, 0] = _rotvec(
        ("y", np.full(n, heading)),
        ("x", np.full(n, -np.pi / 2)),
        ("y", patient_roll(patient, t)),
        n=n,
    )
    slow = np.sin(2 * np.pi * 0.35 * t + ph)
    breath = np.sin(2 * np.pi * 0.25 * t + 0.7 + ph)
    # Left knee drawn up a little and let down again; the right leg shifts slightly.
    lift = np.maximum(0.0, np.sin(2 * np.pi * 0.4 * t + ph - 0.4)) ** 1.5
    out[:, 1] = _rotvec(("x", -0.55 * lift), ("z", -0.05), n=n)
    out[:, 4] = _rotvec(("x", 0.05 + 1.05 * lift), n=n)
    out[:, 7] = _rotvec(("x", 0.25 - 0.2 * lift), n=n)
    out[:, 2] = _rotvec(("x", -0.06 - 0.06 * slow), ("z", 0.06), n=n)
    out[:, 5] = _rotvec(("x", 0.1 + 0.08 * slow), n=n)
    out[:, 8] = _rotvec(("x", 0.3), n=n)
    # Breathing in the spine; the head turns slowly towards the side the body rolls.
    out[:, 3] = _rotvec(("x", 0.02 * breath), n=n)
    out[:, 6] = _rotvec(("x", -0.02 * breath), n=n)
    out[:, 15] = _rotvec(("y", 0.25 * slow + 0.4 * patient_roll(patient, t)), n=n)
    # Arms along the body; the right hand moves to the chest and back, the left lies
    # by the side, its fingers drifting.
    reach = 0.5 - 0.5 * np.cos(2 * np.pi * 0.3 * t + ph)
    out[:, 16] = _rotvec(("z", -1.3 + 0.1 * slow), n=n)
    out[:, 17] = _rotvec(("x", -0.3 * reach), ("z", 1.3 - 0.1 * reach), n=n)
    out[:, 18] = _rotvec(("y", -0.15), n=n)
    out[:, 19] = _rotvec(("y", 0.15 + 1.1 * reach), n=n)
    out[:, 20] = _rotvec(("x", 0.1 * slow), n=n)
    return out.reshape(n, 3 * N_JOINTS)


def standing_poses(stander: Stander, times: np.ndarray) -> np.ndarray:
    """SMPL poses (N, 72) of a calm stance at the given times (seconds)."""
    n = len(times)
    out = np.zeros((n, N_JOINTS, 3))
    heading = np.radians(stander.heading_deg)
    ph = 2 * np.pi * stander.sway_hz * np.asarray(times, float) + stander.phase
    s, c = np.sin(ph), np.cos(ph)
    a = stander.sway
    out[:, 0] = _rotvec(("y", heading + 0.5 * a * s), ("z", 0.6 * a * c), n=n)
    # Feet a little apart, knees soft, weight shifting slowly from leg to leg.
    out[:, 1] = _rotvec(("z", -0.06 - 0.6 * a * c), ("x", -0.02), n=n)
    out[:, 2] = _rotvec(("z", 0.06 - 0.6 * a * c), ("x", -0.02), n=n)
    out[:, 4] = _rotvec(("x", 0.05 + 0.5 * a * np.maximum(0.0, c)), n=n)
    out[:, 5] = _rotvec(("x", 0.05 + 0.5 * a * np.maximum(0.0, -c)), n=n)
    out[:, 7] = _rotvec(("z", 0.06), n=n)
    out[:, 8] = _rotvec(("z", -0.06), n=n)
    out[:, 3] = _rotvec(("y", -0.3 * a * s), n=n)
    out[:, 6] = _rotvec(("z", -0.3 * a * c), n=n)
    out[:, 12] = _rotvec(("y", 0.5 * a * s), n=n)
    out[:, 15] = _rotvec(("x", 0.05 + 0.3 * a * c), n=n)
    # Arms hanging by the sides, elbows slightly bent, a small drift.
    out[:, 16] = _rotvec(("x", 0.05 * s), ("z", -1.25), n=n)
    out[:, 17] = _rotvec(("x", -0.05 * s), ("z", 1.25), n=n)
    out[:, 18] = _rotvec(("y", -0.2), n=n)
    out[:, 19] = _rotvec(("y", 0.2), n=n)
    return out.reshape(n, 3 * N_JOINTS)


def walking_poses(walker: Person, times: np.ndarray) -> np.ndarray:
    """SMPL poses (N, 72) of a walk at the given times (seconds); a :class:`Stander`
    gets its calm stance."""
    if isinstance(walker, Stander):
        return standing_poses(walker, times)
    if isinstance(walker, Patient):
        return lying_poses(walker, times)
    n = len(times)
    out = np.zeros((n, N_JOINTS, 3))
    heading = np.radians(walker.heading_deg)
    ph = 2 * np.pi * walker.cadence_hz * np.asarray(times, float) + walker.phase
    s, c = np.sin(ph), np.cos(ph)
    out[:, 0] = _rotvec(("y", heading + 0.08 * s), ("x", 0.06), n=n)
    # Legs: hip flexion (negative x is forward), knee bends in swing, ankle rolls.
    for hip, knee, ankle, shift in ((1, 4, 7, 0.0), (2, 5, 8, np.pi)):
        out[:, hip] = _rotvec(("x", -0.42 * np.sin(ph + shift)), n=n)
        bend = np.maximum(0.0, np.sin(ph + shift + 0.9)) ** 1.5
        out[:, knee] = _rotvec(("x", 0.12 + 0.75 * bend), n=n)
        out[:, ankle] = _rotvec(("x", 0.12 * np.sin(ph + shift - 0.6)), n=n)
    # Torso counter-rotates against the pelvis; head stays on the path.
    out[:, 3] = _rotvec(("y", -0.03 * s), n=n)
    out[:, 6] = _rotvec(("y", -0.04 * s), ("x", 0.02), n=n)
    out[:, 9] = _rotvec(("y", -0.05 * s), n=n)
    out[:, 12] = _rotvec(("y", 0.04 * s), ("x", -0.05), n=n)
    out[:, 15] = _rotvec(("y", 0.04 * s), ("x", -0.04), n=n)
    # Arms hang down (T-pose rotated by ~70 degrees) and swing against the legs.
    out[:, 13] = _rotvec(("z", -0.08), n=n)
    out[:, 14] = _rotvec(("z", 0.08), n=n)
    out[:, 16] = _rotvec(("x", -walker.arm_swing * np.sin(ph + np.pi)), ("z", -1.2), n=n)
    out[:, 17] = _rotvec(("x", -walker.arm_swing * s), ("z", 1.2), n=n)
    out[:, 18] = _rotvec(("y", -0.25 - 0.2 * np.maximum(0.0, -c)), n=n)
    out[:, 19] = _rotvec(("y", 0.25 + 0.2 * np.maximum(0.0, c)), n=n)
    out[:, 20] = _rotvec(("z", -0.1), n=n)
    out[:, 21] = _rotvec(("z", 0.1), n=n)
    return out.reshape(n, 3 * N_JOINTS)


def walking_ground_track(walker: Person, times: np.ndarray) -> np.ndarray:
    """Root translation on the ground plane (N, 3), height 0 (set from the feet); a
    :class:`Stander` and a :class:`Patient` stay on their spot."""
    base = np.array([walker.start[0], 0.0, walker.start[1]])
    speed = walker.speed_m_s if isinstance(walker, Walker) else 0.0
    return base + np.outer(np.asarray(times, float) * speed, walker.direction)


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """World-to-camera 4x4 pose (OpenCV axes) of a camera at ``eye`` facing ``target``."""
    eye = np.asarray(eye, float)
    forward = np.asarray(target, float) - eye
    forward /= np.linalg.norm(forward)
    up_v = np.asarray(up, float)
    down = -(up_v - (up_v @ forward) * forward)
    down /= np.linalg.norm(down)
    right = np.cross(down, forward)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward])
    pose[:3, 3] = -pose[:3, :3] @ eye
    return pose


def camera_path(
    targets: np.ndarray,
    *,
    offset: np.ndarray,
    travel: np.ndarray,
    rng: np.random.Generator,
    shake_m: float = 0.004,
) -> np.ndarray:
    """Camera poses (N, 4, 4) moving along ``travel`` and panning to follow ``targets``.

    ``offset`` is the camera's start position relative to the first target; the
    camera then moves by ``travel`` over the sequence (eased in and out), plus a
    small smooth shake like a hand-held camera.
    """
    n = len(targets)
    u = np.linspace(0.0, 1.0, n)
    ease = 0.5 - 0.5 * np.cos(np.pi * u)
    eyes = targets[0] + offset + np.outer(ease, travel)
    freq = rng.uniform(0.5, 1.5, size=3)
    phase = rng.uniform(0, 2 * np.pi, size=3)
    shake = shake_m * np.sin(np.outer(np.arange(n) / FPS * 2 * np.pi, freq) + phase)
    return np.stack([look_at(eyes[i] + shake[i], targets[i]) for i in range(n)])


def intrinsics(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """K with fx = fy = 1.1 * width and the principal point near the image centre."""
    f = 1.1 * width
    cx = (width - 1) / 2.0 + rng.uniform(-0.01, 0.01) * width
    cy = (height - 1) / 2.0 + rng.uniform(-0.01, 0.01) * height
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
