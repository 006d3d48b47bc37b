"""The predictions file ``farm eval`` reads, and its validation.

Predictions are matched to the ground truth by annotation id (one image can hold two
subjects). Any mismatch (a missing or unknown id, a wrong number of joints, a NaN) is a
:class:`~farm.errors.DataError` naming the file and the ``predictions.<id>.<set>`` key:
a score over other subjects is another number. The format: ARCHITECTURE.md, "File
formats".
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from farm.errors import DataError
from farm.evaluate.pa_mpjpe import H36M_TO_LSP14

FORMAT = "blanketgen-predictions"
VERSION = 1
#: Joint sets a predictions file may carry, with their joint counts.
JOINT_SETS: dict[str, int] = {"h36m17": 17, "lsp14": 14, "smpl24": 24}
_UNITS = {"m": 1.0, "mm": 0.001}
_SHOWN_IDS = 5


@dataclass(frozen=True)
class Predictions:
    """One model's joints, rows in the order of ``ids`` (metres)."""

    path: Path
    name: str
    ids: np.ndarray  # (N,) int64 annotation ids
    lsp14: np.ndarray | None  # (N, 14, 3)
    smpl24: np.ndarray | None  # (N, 24, 3)

    def rows_for(self, ids: np.ndarray) -> np.ndarray:
        """Row index of each of ``ids`` (all must be present: checked by ``match``)."""
        order = np.argsort(self.ids)
        pos = np.searchsorted(self.ids, ids, sorter=order)
        return order[pos]


def _fail(path: Path, key: str | None, expected: str, got: str | None = None) -> DataError:
    return DataError(path, key, expected, got)


def load_predictions(path: Path) -> Predictions:
    """Read and validate one predictions file (structure, shapes, finiteness)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise _fail(path, None, "an existing predictions file", "no such file") from None
    except json.JSONDecodeError as exc:
        raise _fail(path, None, "valid JSON", str(exc)) from None
    if not isinstance(doc, dict):
        raise _fail(path, None, "a JSON object", type(doc).__name__)
    if doc.get("format") != FORMAT:
        raise _fail(path, "format", repr(FORMAT), repr(doc.get("format")))
    if doc.get("version") != VERSION:
        raise _fail(path, "version", str(VERSION), repr(doc.get("version")))
    units = doc.get("units", "m")
    if units not in _UNITS:
        raise _fail(path, "units", f"one of {list(_UNITS)}", repr(units))
    sets = doc.get("joint_sets")
    if (
        not isinstance(sets, list)
        or not sets
        or any(s not in JOINT_SETS for s in sets)
        or len(set(sets)) != len(sets)
    ):
        raise _fail(
            path, "joint_sets", f"a non-empty list of distinct {list(JOINT_SETS)}", repr(sets)
        )
    if "h36m17" in sets and "lsp14" in sets:
        raise _fail(path, "joint_sets", "h36m17 or lsp14, not both", repr(sets))
    preds = doc.get("predictions")
    if not isinstance(preds, dict) or not preds:
        raise _fail(
            path, "predictions", "a non-empty object keyed by annotation id", type(preds).__name__
        )
    name = doc.get("name", path.stem)
    if not isinstance(name, str) or not name:
        raise _fail(path, "name", "a non-empty string", repr(name))

    ids = np.empty(len(preds), dtype=np.int64)
    arrays: dict[str, np.ndarray] = {
        s: np.empty((len(preds), JOINT_SETS[s], 3), dtype=np.float64) for s in sets
    }
    for row, (key, entry) in enumerate(preds.items()):
        try:
            ids[row] = int(key)
        except ValueError:
            raise _fail(path, f"predictions.{key}", "an integer annotation id as key") from None
        if not isinstance(entry, dict):
            raise _fail(path, f"predictions.{key}", f"an object with {sets}", type(entry).__name__)
        for s in sets:
            field = f"predictions.{key}.{s}"
            if s not in entry:
                raise _fail(
                    path, field, f"{JOINT_SETS[s]} x 3 joints (joint_sets lists {s})", "missing"
                )
            try:
                value = np.asarray(entry[s], dtype=np.float64)
            except (TypeError, ValueError):
                raise _fail(
                    path, field, f"{JOINT_SETS[s]} x 3 numbers", "non-numeric values"
                ) from None
            if value.shape != (JOINT_SETS[s], 3):
                raise _fail(path, field, f"shape ({JOINT_SETS[s]}, 3)", f"shape {value.shape}")
            if not np.isfinite(value).all():
                raise _fail(path, field, "finite numbers", "NaN or infinity")
            arrays[s][row] = value
    if len(np.unique(ids)) != len(ids):
        raise _fail(
            path, "predictions", "each annotation id once", "duplicate ids (e.g. '1' and '01')"
        )
    scale = _UNITS[units]
    lsp14 = None
    if "h36m17" in arrays:
        lsp14 = arrays["h36m17"][:, list(H36M_TO_LSP14)] * scale
    elif "lsp14" in arrays:
        lsp14 = arrays["lsp14"] * scale
    smpl24 = arrays["smpl24"] * scale if "smpl24" in arrays else None
    return Predictions(path=path, name=name, ids=ids, lsp14=lsp14, smpl24=smpl24)


def match(pred: Predictions, gt_ids: np.ndarray, gt_source: str) -> np.ndarray:
    """Rows of ``pred`` in ground-truth order; an error if the id sets differ."""
    gt_set = np.asarray(gt_ids, dtype=np.int64)
    checks = (
        (np.setdiff1d(gt_set, pred.ids), f"one entry per annotation of {gt_source}"
         f" ({len(gt_set)} ids)", "ids missing"),
        (np.setdiff1d(pred.ids, gt_set), f"only annotation ids of {gt_source}",
         "unknown ids"),
    )  # fmt: skip
    for ids, expected, what in checks:
        if len(ids):
            shown = ", ".join(str(i) for i in ids[:_SHOWN_IDS])
            hint = " (another split or export?)" if what == "unknown ids" else ""
            got = f"{len(ids)} {what}, e.g. {shown}{hint}"
            raise _fail(pred.path, "predictions", expected, got)
    return pred.rows_for(gt_set)


def write_predictions(
    path: Path,
    ids: np.ndarray,
    *,
    h36m17: np.ndarray | None = None,
    smpl24: np.ndarray | None = None,
    name: str | None = None,
) -> None:
    """Write a predictions file (used by tests and by converters of model outputs)."""
    sets: dict[str, np.ndarray] = {}
    if h36m17 is not None:
        sets["h36m17"] = np.asarray(h36m17)
    if smpl24 is not None:
        sets["smpl24"] = np.asarray(smpl24)
    if not sets:
        raise ValueError("write_predictions needs h36m17 and/or smpl24")
    doc: dict[str, object] = {"format": FORMAT, "version": VERSION, "units": "m"}
    if name:
        doc["name"] = name
    doc["joint_sets"] = list(sets)
    doc["predictions"] = {
        str(int(aid)): {s: np.round(a[i], 6).tolist() for s, a in sets.items()}
        for i, aid in enumerate(ids)
    }
    Path(path).write_text(json.dumps(doc))
