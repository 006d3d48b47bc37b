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


Person = Walker | Stander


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
    :class:`Stander` stays on its spot."""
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
