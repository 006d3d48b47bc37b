"""Generate a small dataset in the exact 3DPW and SMPL formats (tests and the demo).

``write_sample(out)`` writes ``out/3DPW`` (sequence pickles and rendered frames) and
``out/smpl`` (generated SMPL_{NEUTRAL,MALE,FEMALE}.pkl, J_regressor_h36m.npy);
``write_sample(out, displace=[GtDisplacement(...)])`` moves a subject's stored ground
truth over a stretch of frames on purpose (:mod:`farm.sample.displace`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from farm.sample.displace import DisplacementError, GtDisplacement
    from farm.sample.sequence import SampleInfo, SampleSequence, write_sample

#: Where each public name lives: the generator pulls in torch, the displacements do not.
_HOMES = {
    "SampleInfo": "sequence",
    "SampleSequence": "sequence",
    "write_sample": "sequence",
    "GtDisplacement": "displace",
    "DisplacementError": "displace",
}
__all__ = ["DisplacementError", "GtDisplacement", "SampleInfo", "SampleSequence", "write_sample"]


def __getattr__(name: str) -> Any:
    """Import the generator (torch, smplx) only when it is used, so ``farm`` starts fast."""
    if name in _HOMES:
        import importlib

        return getattr(importlib.import_module(f"farm.sample.{_HOMES[name]}"), name)
    raise AttributeError(f"module 'farm.sample' has no attribute {name!r}")
