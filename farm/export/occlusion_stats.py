"""How varied the blanket's occlusion is: per joint, and in distinct sets of joints.

A dataset whose blanket hides the same joints in every frame teaches a model one
pattern ("legs hidden, upper body free"). Two numbers per split say how far it is
from that, over the *blanket annotations* (those of the subject the blanket was
simulated on, ``occluded`` in the annotation files), from their per-joint labels
(``smpl_joint_occluded``, the blanket's alpha mask at each SMPL joint):

- ``per_joint``: each SMPL joint's share of blanket annotations in which it is under
  the blanket;
- ``distinct_sets``: how many different sets of occluded joints occur (an
  annotation's set is the joints it has under the blanket; the empty set counts).

The export keeps each video's counts in its index (:meth:`JointOcclusion.to_info`),
so an unchanged video costs nothing; ``stats.json`` has them per split and in total
under ``occlusion``. ``bench/bench_fidelity.py`` prints the same per preset
(:meth:`JointOcclusion.from_bits`).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from farm.dataset.smpl_layout import JOINT_NAMES, N_JOINTS

#: Decimals of the shares in stats.json.
SHARE_DECIMALS = 4


def _bitmask(bits: Iterable[int | bool]) -> int:
    return sum(1 << j for j, b in enumerate(bits) if b)


@dataclass
class JointOcclusion:
    """Occlusion counts over some blanket annotations (module doc)."""

    annotations: int = 0
    per_joint: list[int] = field(default_factory=lambda: [0] * N_JOINTS)
    #: Each distinct set of occluded joints as a bitmask (bit j: SMPL joint j).
    sets: set[int] = field(default_factory=set)

    @classmethod
    def from_annotations(cls, annotations: Iterable[dict]) -> JointOcclusion:
        """The counts of a video's annotation records: those with ``occluded`` set
        (the blanket's subject), from their ``smpl_joint_occluded``."""
        bits = [a["smpl_joint_occluded"] for a in annotations if a.get("occluded")]
        return cls.from_bits(np.asarray(bits, dtype=bool).reshape(-1, N_JOINTS))

    @classmethod
    def from_bits(cls, bits: np.ndarray) -> JointOcclusion:
        """The counts of (N, 24) per-joint occlusion bits, one row per annotation."""
        bits = np.asarray(bits, dtype=bool).reshape(-1, N_JOINTS)
        return cls(
            annotations=len(bits),
            per_joint=bits.sum(axis=0).astype(int).tolist(),
            sets={_bitmask(row) for row in bits},
        )

    def add(self, other: JointOcclusion) -> None:
        self.annotations += other.annotations
        self.per_joint = [a + b for a, b in zip(self.per_joint, other.per_joint, strict=True)]
        self.sets |= other.sets

    def to_info(self) -> dict:
        """As a video's entry of the export index keeps it."""
        return {"annotations": self.annotations, "per_joint": self.per_joint,
                "sets": sorted(self.sets)}  # fmt: skip

    @classmethod
    def from_info(cls, info: dict) -> JointOcclusion:
        return cls(int(info["annotations"]), [int(n) for n in info["per_joint"]],
                   {int(s) for s in info["sets"]})  # fmt: skip

    def shares(self) -> dict[str, float | None]:
        """Each joint's share of the annotations (None: no annotation)."""
        n = self.annotations
        return {
            name: round(c / n, SHARE_DECIMALS) if n else None
            for name, c in zip(JOINT_NAMES, self.per_joint, strict=True)
        }

    def to_dict(self) -> dict:
        """``stats.json``'s ``occlusion`` of a split."""
        return {
            "blanket_annotations": self.annotations,
            "per_joint": self.shares(),
            "distinct_sets": len(self.sets),
        }
