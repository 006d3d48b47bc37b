"""The inputs of ``farm eval`` for 2D models: an export's COCO keypoints and a model's
predictions in COCO's results format.

The ground truth is ``<export>/json/3DPW_<split>_coco_keypoints.json``
(``farm export --coco-keypoints``; :mod:`farm.export.coco_keypoints` documents it),
read with pycocotools as COCOeval reads it. Predictions are COCO's keypoint results,
what mmpose's ``CocoMetric`` writes and COCOeval's ``loadRes`` reads: a JSON list of
``{"image_id", "category_id": 1, "keypoints": [x, y, score] * 17, "score"}``, any
number per image. Anything else is a :class:`~farm.errors.DataError` naming the file,
the entry (``[i].keypoints``) and what was expected: a score over other images is
another number.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pycocotools.coco import COCO

from farm.errors import DataError
from farm.export.layout import coco_keypoints_file

N_KEYPOINTS = 17


@dataclass(frozen=True)
class KeypointTruth:
    """One split's COCO keypoint annotations, rows sorted by annotation id."""

    source: Path
    coco: COCO
    ids: np.ndarray  # (N,) annotation ids
    image_ids: np.ndarray  # (N,)
    xy: np.ndarray  # (N, 17, 2) pixels
    v: np.ndarray  # (N, 17) COCO's flags: 0 outside the image, 1 under the blanket, 2 visible
    bbox: np.ndarray  # (N, 4) x, y, w, h
    area: np.ndarray  # (N,)


@dataclass(frozen=True)
class KeypointResults:
    """One model's predictions (COCO results), validated against a :class:`KeypointTruth`."""

    path: Path
    name: str
    entries: list[dict]  # as read, for COCOeval
    image_ids: np.ndarray  # (M,)
    xy: np.ndarray  # (M, 17, 2)
    scores: np.ndarray  # (M,)


def _quiet_coco(dataset: dict) -> COCO:
    """A pycocotools COCO of ``dataset`` without its prints."""
    coco = COCO()
    coco.dataset = dataset
    with contextlib.redirect_stdout(io.StringIO()):
        coco.createIndex()
    return coco


def _read_json(path: Path, what: str) -> object:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise DataError(path, None, what, "no such file") from None
    except OSError as exc:  # a folder, no permission
        raise DataError(path, None, what, exc.strerror or str(exc)) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(path, None, "valid JSON", str(exc)) from None


def is_keypoint_results(path: Path) -> bool:
    """Whether a predictions file is COCO keypoint results (a JSON list) rather than the
    3D predictions format (a JSON object): ``farm eval`` picks its mode by this."""
    try:
        with Path(path).open("rb") as fh:
            head = fh.read(4096).lstrip()
    except FileNotFoundError:
        raise DataError(path, None, "an existing predictions file", "no such file") from None
    except OSError as exc:  # a folder, no permission
        why = exc.strerror or str(exc)
        raise DataError(path, None, "a readable predictions file", why) from None
    return head.startswith(b"[")


def load_keypoint_truth(export_dir: Path, split: str) -> KeypointTruth:
    """Read one split's COCO keypoints of an export; errors name the file and field."""
    path = coco_keypoints_file(export_dir, split)
    what = f"the {split} COCO keypoints of an export (farm export --coco-keypoints)"
    doc = _read_json(path, what)
    if not isinstance(doc, dict) or not isinstance(doc.get("annotations"), list):
        raise DataError(path, "annotations", "a COCO keypoints file with annotations[]")
    anns = doc["annotations"]
    if not anns:
        raise DataError(path, "annotations", "at least one annotation", "none (nothing exported?)")
    for i, a in enumerate(anns):
        if not isinstance(a, dict):
            raise DataError(path, f"annotations[{i}]", "an object")
        for key in ("id", "image_id"):
            if not isinstance(a.get(key), int) or isinstance(a.get(key), bool):
                raise DataError(path, f"annotations[{i}].{key}", "an integer", repr(a.get(key)))
    anns = sorted(anns, key=lambda a: a["id"])
    for a in anns:
        kps = a.get("keypoints")
        if not isinstance(kps, list) or len(kps) != 3 * N_KEYPOINTS:
            raise DataError(
                path, f"annotations[id={a.get('id')}].keypoints", f"{3 * N_KEYPOINTS} numbers"
            )
        box = a.get("bbox")
        if not isinstance(box, list) or len(box) != 4 or not all(_number(x) for x in box):
            raise DataError(path, f"annotations[id={a.get('id')}].bbox", "[x, y, w, h]")
        if not (box[2] > 0 and box[3] > 0):  # PCK and NME are normalised by it
            raise DataError(
                path, f"annotations[id={a['id']}].bbox", "a box of positive width and height",
                f"{box[2]} x {box[3]}",
            )  # fmt: skip
    kps = np.array([a["keypoints"] for a in anns], dtype=np.float64).reshape(-1, N_KEYPOINTS, 3)
    return KeypointTruth(
        source=path,
        coco=_quiet_coco(doc),
        ids=np.array([a["id"] for a in anns], dtype=np.int64),
        image_ids=np.array([a["image_id"] for a in anns], dtype=np.int64),
        xy=kps[..., :2],
        v=kps[..., 2].astype(np.int64),
        bbox=np.array([a["bbox"] for a in anns], dtype=np.float64),
        area=np.array([a.get("area", a["bbox"][2] * a["bbox"][3]) for a in anns], dtype=np.float64),
    )


def _number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and np.isfinite(value)


def load_keypoint_results(path: Path, truth: KeypointTruth) -> KeypointResults:
    """Read and validate one COCO keypoint results file against the ground truth."""
    path = Path(path)
    doc = _read_json(path, "an existing predictions file")
    expected_entry = '{"image_id", "category_id": 1, "keypoints": [x, y, score] * 17, "score"}'
    if not isinstance(doc, list) or not doc:
        raise DataError(path, None, f"a non-empty JSON list of {expected_entry}")
    known = set(truth.coco.imgs)
    n = 3 * N_KEYPOINTS
    for i, e in enumerate(doc):
        if not isinstance(e, dict):
            raise DataError(path, f"[{i}]", expected_entry, type(e).__name__)
        img = e.get("image_id")
        if not isinstance(img, int) or isinstance(img, bool):
            raise DataError(path, f"[{i}].image_id", "an integer image id", repr(img))
        if img not in known:
            raise DataError(
                path, f"[{i}].image_id", f"the id of an image of {truth.source}",
                f"{img} (another split or export?)",
            )  # fmt: skip
        if e.get("category_id") != 1:
            raise DataError(path, f"[{i}].category_id", "1 (person)", repr(e.get("category_id")))
        kps = e.get("keypoints")
        if not isinstance(kps, list) or len(kps) != n:
            got = f"{len(kps)} values" if isinstance(kps, list) else repr(type(kps).__name__)
            raise DataError(path, f"[{i}].keypoints", f"{n} numbers (17 x [x, y, score])", got)
        if not all(_number(x) for x in kps):
            raise DataError(path, f"[{i}].keypoints", "finite numbers", "NaN, infinity or text")
        if not _number(e.get("score")):
            raise DataError(path, f"[{i}].score", "a finite number", repr(e.get("score")))
    kps = np.array([e["keypoints"] for e in doc], dtype=np.float64).reshape(-1, N_KEYPOINTS, 3)
    return KeypointResults(
        path=path,
        name=path.stem,
        entries=copy.deepcopy(doc),
        image_ids=np.array([e["image_id"] for e in doc], dtype=np.int64),
        xy=kps[..., :2],
        scores=np.array([e["score"] for e in doc], dtype=np.float64),
    )


def subset_coco(truth: KeypointTruth, keep: np.ndarray) -> COCO:
    """The ground truth with only the keypoints ``keep`` (N, 17) labelled: the others
    get ``v = 0`` and ``num_keypoints`` counts the rest, so COCOeval scores those alone
    (an annotation left with none is ignored, as COCOeval ignores any such)."""
    doc = copy.deepcopy(truth.coco.dataset)
    row = {int(a): r for r, a in enumerate(truth.ids)}
    for a in doc["annotations"]:
        r = row[int(a["id"])]
        kps = np.asarray(a["keypoints"], dtype=np.float64).reshape(N_KEYPOINTS, 3)
        kps[~keep[r]] = 0.0
        a["keypoints"] = kps.ravel().tolist()
        a["num_keypoints"] = int((kps[:, 2] > 0).sum())
    return _quiet_coco(doc)
