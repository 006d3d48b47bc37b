"""Ground truth displaced on purpose, so the ground-truth check has something to find.

``write_sample(..., displace=[...])`` (``farm sample --displace-gt``) turns and shifts
one subject's *stored* ground truth over a stretch of frames while the images and
``poses2d`` keep showing the true person, as in a real 3DPW error. What it changes:
ARCHITECTURE.md, "The sample". Light (numpy, scipy, pydantic): ``farm sample`` parses
its option before it imports the generator (torch).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from scipy.spatial.transform import Rotation

#: The ``--displace-gt`` form; DEG (degrees about the vertical) is optional.
DISPLACE_FORM = "SEQUENCE:SUBJECT:FIRST-LAST:DX,DY,DZ[:DEG]"
DISPLACE_EXAMPLE = "courtyard_pair_00:1:50-69:0.3,0,0:20"


class DisplacementError(ValueError):
    """A displacement that cannot be applied: malformed, or naming a sequence, subject
    or frame the sample does not have (the CLI reports it against ``--displace-gt``)."""


class GtDisplacement(BaseModel):
    """One subject's ground truth moved over frames ``first..last`` (module doc)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    sequence: str = Field(min_length=1, description="Sequence name, e.g. courtyard_pair_00.")
    subject: int = Field(ge=0, description="Subject index in the sequence file.")
    first: int = Field(ge=0, description="First displaced frame (image number).")
    last: int = Field(ge=0, description="Last displaced frame, inclusive.")
    shift_m: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="Shift in metres, world frame (y is up)."
    )
    rotate_deg: float = Field(
        0.0, description="Rotation in degrees about the vertical axis through the pelvis."
    )

    @model_validator(mode="after")
    def _sensible(self) -> GtDisplacement:
        if self.last < self.first:
            raise ValueError(f"frame range {self.first}-{self.last} ends before it starts")
        if not any(self.shift_m) and self.rotate_deg == 0.0:
            raise ValueError("a displacement that moves nothing (zero shift, zero rotation)")
        return self

    @property
    def frames(self) -> range:
        """The displaced frames."""
        return range(self.first, self.last + 1)

    def describe(self) -> str:
        """One line for a person: which frames moved and how."""
        dx, dy, dz = self.shift_m
        parts = []
        if any(self.shift_m):
            parts.append(f"shifted ({dx:g}, {dy:g}, {dz:g}) m")
        if self.rotate_deg:
            parts.append(f"turned {self.rotate_deg:g} deg about the vertical")
        return (
            f"{self.sequence} subject {self.subject} frames {self.first}-{self.last}: "
            + ", ".join(parts)
        )

    @classmethod
    def parse(cls, text: str) -> GtDisplacement:
        """``SEQUENCE:SUBJECT:FIRST-LAST:DX,DY,DZ[:DEG]`` (:data:`DISPLACE_FORM`).

        Raises :class:`DisplacementError` naming the expected form and what was wrong.
        """

        def bad(why: str) -> DisplacementError:
            return DisplacementError(
                f"{text!r}: {why}; expected {DISPLACE_FORM} (e.g. {DISPLACE_EXAMPLE})"
            )

        parts = text.strip().split(":")
        if len(parts) not in (4, 5):
            raise bad(f"{len(parts)} ':'-separated fields, not 4 or 5")
        sequence, subject, frames, shift = parts[:4]
        try:
            subject_i = int(subject)
        except ValueError:
            raise bad(f"subject {subject!r} is not an integer") from None
        first, sep, last = frames.partition("-")
        try:
            first_i, last_i = int(first), int(last)
        except ValueError:
            raise bad(f"frames {frames!r} are not FIRST-LAST integers") from None
        if not sep:
            raise bad(f"frames {frames!r} are not FIRST-LAST")
        xyz = shift.split(",")
        try:
            shift_xyz = tuple(float(v) for v in xyz)
        except ValueError:
            raise bad(f"shift {shift!r} is not three numbers DX,DY,DZ") from None
        if len(shift_xyz) != 3:
            raise bad(f"shift {shift!r} is not three numbers DX,DY,DZ")
        rotate = 0.0
        if len(parts) == 5:
            try:
                rotate = float(parts[4])
            except ValueError:
                raise bad(f"rotation {parts[4]!r} is not a number of degrees") from None
        if not all(math.isfinite(v) for v in (*shift_xyz, rotate)):
            raise bad("shift and rotation must be finite")
        try:
            return cls(
                sequence=sequence,
                subject=subject_i,
                first=first_i,
                last=last_i,
                shift_m=shift_xyz,  # type: ignore[arg-type]  # three floats, checked above
                rotate_deg=rotate,
            )
        except ValidationError as exc:
            why = "; ".join(
                (f"{'.'.join(map(str, e['loc']))}: " if e["loc"] else "")
                + str(e["msg"]).removeprefix("Value error, ")
                for e in exc.errors()
            )
            raise bad(why) from None

    def _rotation(self) -> Rotation:
        return Rotation.from_euler("y", self.rotate_deg, degrees=True)

    def turn_orientations(self, global_orient: np.ndarray) -> np.ndarray:
        """(K, 3) axis-angle global orientations turned about the world vertical."""
        g = Rotation.from_rotvec(np.asarray(global_orient, dtype=np.float64))
        return (self._rotation() * g).as_rotvec()

    def move_joints(self, joints: np.ndarray) -> np.ndarray:
        """(K, J, 3) world joints (joint 0 the pelvis) turned about the vertical through
        each frame's pelvis, then shifted."""
        joints = np.asarray(joints, dtype=np.float64)
        pelvis = joints[:, :1]
        R = self._rotation().as_matrix()
        return (joints - pelvis) @ R.T + pelvis + np.asarray(self.shift_m)


def check_displacements(
    displace: list[GtDisplacement] | tuple[GtDisplacement, ...],
    subjects: dict[str, int],
    n_frames: int,
) -> None:
    """Every displacement names a written sequence, one of its subjects and frames it
    has (``subjects``: sequence name -> number of subjects); else DisplacementError."""
    for d in displace:
        if d.sequence not in subjects:
            raise DisplacementError(
                f"{d.describe()}: no sequence {d.sequence!r} in this sample;"
                f" it has {sorted(subjects)}"
            )
        if d.subject >= subjects[d.sequence]:
            raise DisplacementError(
                f"{d.describe()}: {d.sequence} has subjects 0..{subjects[d.sequence] - 1}"
            )
        if d.last >= n_frames:
            raise DisplacementError(f"{d.describe()}: the sequences have frames 0..{n_frames - 1}")


def apply_displacement(
    d: GtDisplacement,
    arrays: dict[str, np.ndarray],
    frame_ids: np.ndarray,
) -> None:
    """Displace one subject's ground truth in place: ``arrays`` holds its ``poses``
    (N, 72), ``trans`` (N, 3), ``jointPositions`` (N, 72), ``poses_60Hz`` (M, 72) and
    ``trans_60Hz`` (M, 3); ``frame_ids`` the sequence's ``img_frame_ids``."""
    k = np.arange(d.first, d.last + 1)
    shift = np.asarray(d.shift_m, dtype=np.float64)
    poses, trans, joints = arrays["poses"], arrays["trans"], arrays["jointPositions"]
    joints[k] = d.move_joints(joints[k].reshape(len(k), -1, 3)).reshape(len(k), -1)
    poses[k, :3] = d.turn_orientations(poses[k, :3])
    trans[k] += shift
    rows = np.arange(int(frame_ids[d.first]), int(frame_ids[d.last]) + 1)
    arrays["poses_60Hz"][rows, :3] = d.turn_orientations(arrays["poses_60Hz"][rows, :3])
    arrays["trans_60Hz"][rows] += shift
