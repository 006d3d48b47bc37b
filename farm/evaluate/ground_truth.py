"""The ground truth ``farm eval`` scores against: one split of an export.

It is read from the same COCO-style JSON that HybrIK trains on
(``<export>/json/3DPW_<split>_new.json``, named by the export:
:func:`farm.export.layout.annotation_file`), so what is scored is exactly what a model
was given. Besides HybrIK's fields the export carries, per annotation, whether the
subject is the one under the blanket (``occluded``) and per-joint occlusion labels
from the blanket's alpha mask (``smpl_joint_occluded``, ``h36m_joint_occluded``):
see :mod:`farm.export.annotations`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import msgspec
import numpy as np
import orjson

from farm.errors import DataError
from farm.evaluate.pa_mpjpe import H36M_TO_LSP14
from farm.export.layout import annotation_file
from farm.util.raw_json import error_place, parse_many


@dataclass(frozen=True)
class GroundTruth:
    """One split's annotations as arrays, rows sorted by annotation id."""

    source: Path
    ids: np.ndarray  # (N,) int64
    occluded: np.ndarray  # (N,) bool: the subject under the blanket
    lsp14: np.ndarray  # (N, 14, 3) metres, camera frame
    smpl24: np.ndarray  # (N, 24, 3) metres, camera frame
    lsp14_joint_occluded: np.ndarray  # (N, 14) bool
    smpl24_joint_occluded: np.ndarray  # (N, 24) bool

    def __len__(self) -> int:
        return len(self.ids)


class _Annotation(msgspec.Struct):
    """The fields scored, of one annotation; every other field is skipped unparsed."""

    id: int
    h36m_joints: msgspec.Raw = msgspec.Raw()  # empty: absent
    smpl_joint_cam: msgspec.Raw = msgspec.Raw()
    occluded: bool | int = False
    smpl_joint_occluded: msgspec.Raw = msgspec.Raw()
    h36m_joint_occluded: msgspec.Raw = msgspec.Raw()


class _Split(msgspec.Struct):
    annotations: list[_Annotation]


_DECODER = msgspec.json.Decoder(_Split)


def _one(path: Path, ann: _Annotation, key: str, shape: tuple[int, ...]) -> np.ndarray:
    where = f"annotations[id={ann.id}].{key}"
    raw = getattr(ann, key)
    if not len(raw):
        raise DataError(path, where, f"an array of shape {shape}", "missing")
    try:
        value = np.asarray(orjson.loads(bytes(raw)), dtype=np.float64)
    except (TypeError, ValueError, orjson.JSONDecodeError):
        raise DataError(path, where, "numbers") from None
    if value.size != int(np.prod(shape)):
        raise DataError(path, where, f"{shape}", f"{value.shape}")
    return value.reshape(shape)


def _block(
    path: Path, anns: list[_Annotation], key: str, shape: tuple[int, ...], optional: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Field ``key`` of every annotation as (N, *shape), parsed in one call when it is
    well formed everywhere (else one by one, for an error that names the annotation);
    with ``optional``, annotations without it get zeros. Returns (values, present)."""
    raws = [getattr(a, key) for a in anns]
    present = np.array([len(r) > 0 for r in raws], dtype=bool)
    out = np.zeros((len(anns), *shape))
    if not optional and not present.all():
        first = anns[int(np.argmin(present))]
        raise DataError(path, f"annotations[id={first.id}].{key}", f"an array of shape {shape}",
                        "missing")  # fmt: skip
    rows = np.flatnonzero(present)
    if not len(rows):
        return out, present
    block = parse_many([raws[i] for i in rows])
    if block is None or block.shape != (len(rows), *shape):
        block = np.stack([_one(path, anns[i], key, shape) for i in rows])
    out[rows] = block
    return out, present


def load_ground_truth(export_dir: Path, split: str) -> GroundTruth:
    """Read one split of an export; errors name the file and the annotation id."""
    path = annotation_file(export_dir, split)
    try:
        doc = _DECODER.decode(path.read_bytes())
    except FileNotFoundError:
        raise DataError(
            path, None, f"the {split} annotations of an export (farm export)", "no such file"
        ) from None
    except msgspec.ValidationError as exc:
        place = error_place(exc) or "annotations"
        raise DataError(path, place, "an export's annotations", str(exc)) from None
    except msgspec.DecodeError as exc:
        raise DataError(path, None, "valid JSON", str(exc)) from None
    anns = doc.annotations
    if not anns:
        raise DataError(path, "annotations", "at least one annotation", "none (nothing exported?)")
    anns = sorted(anns, key=lambda a: a.id)
    ids = np.array([a.id for a in anns], dtype=np.int64)
    if len(np.unique(ids)) != len(anns):
        raise DataError(path, "annotations[].id", "unique ids", "duplicates")
    h36m, _ = _block(path, anns, "h36m_joints", (17, 3))
    smpl, _ = _block(path, anns, "smpl_joint_cam", (24, 3))
    occ = np.array([bool(a.occluded) for a in anns])
    smpl_occ = _block(path, anns, "smpl_joint_occluded", (24,), optional=True)[0] > 0
    h36m_occ = _block(path, anns, "h36m_joint_occluded", (17,), optional=True)[0] > 0
    lsp = list(H36M_TO_LSP14)
    return GroundTruth(
        source=path,
        ids=ids,
        occluded=occ,
        lsp14=h36m[:, lsp],
        smpl24=smpl,
        lsp14_joint_occluded=h36m_occ[:, lsp],
        smpl24_joint_occluded=smpl_occ,
    )
