"""Scores of a 2D model's COCO keypoints against an export: OKS AP, PCK and NME, each
on the keypoints under the blanket (``v = 1``) and on the visible ones (``v = 2``).

- **OKS AP**: pycocotools' COCOeval (``iouType="keypoints"``, COCO's sigmas, AP over
  OKS 0.50:0.95). *all* scores every labelled keypoint; *visible* and *occluded* score
  the ground truth with only those keypoints labelled (the others set to ``v = 0``,
  :func:`farm.evaluate.coco_keypoints.subset_coco`), so an annotation without any
  occluded keypoint drops out of the occluded AP as COCOeval drops any such.
- **Matching** for PCK and NME: per image, predictions by descending score each take
  the unmatched annotation with the highest OKS (COCOeval's greedy rule, without its
  threshold, so a poor prediction is scored as poor rather than dropped). Annotations
  left without a prediction are counted (``unmatched``) and left out of PCK and NME;
  OKS AP counts them as misses.
- **PCK@a**: the share of keypoints within ``a * max(w, h)`` of the truth, ``w, h``
  the annotation's box (mmpose's ``PCKAccuracy(norm_item="bbox")``); at 0.05 and 0.2.
- **NME**: the mean distance divided by ``sqrt(w * h)``, the box's geometric mean
  side, the same scale OKS uses (``s**2 = area = w * h`` here).

Keypoints outside the image (``v = 0``) are never scored.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pycocotools.cocoeval import COCOeval

from farm.evaluate.coco_keypoints import KeypointResults, KeypointTruth, subset_coco

#: COCO's per-keypoint OKS sigmas (pycocotools' ``Params.kpt_oks_sigmas``).
SIGMAS = np.array(
    [0.26, 0.25, 0.25, 0.35, 0.35, 0.79, 0.79, 0.72, 0.72, 0.62, 0.62, 1.07, 1.07, 0.87, 0.87,
     0.89, 0.89]
) / 10.0  # fmt: skip
PCK_THRESHOLDS = (0.05, 0.2)
#: The keypoint subsets scored, by COCO's flag.
SUBSETS = ("all", "visible", "occluded")


def subset_mask(v: np.ndarray, subset: str) -> np.ndarray:
    """The keypoints of a subset: all labelled (v > 0), visible (2) or occluded (1)."""
    return {"all": v > 0, "visible": v == 2, "occluded": v == 1}[subset]


def oks(pred_xy: np.ndarray, gt_xy: np.ndarray, v: np.ndarray, area: float) -> float:
    """COCO's object keypoint similarity of one prediction (17, 2) with one annotation
    (COCOeval.computeOks); NaN for an annotation without labelled keypoints."""
    labelled = v > 0
    if not labelled.any():
        return float("nan")
    d2 = ((pred_xy - gt_xy) ** 2).sum(axis=1)
    e = d2 / (2.0 * SIGMAS) ** 2 / (area + np.spacing(1)) / 2.0
    return float(np.exp(-e[labelled]).mean())


def match(results: KeypointResults, truth: KeypointTruth) -> np.ndarray:
    """For each annotation, the row of its prediction, -1 where none (module doc)."""
    matched = np.full(len(truth.ids), -1, dtype=np.int64)
    by_image: dict[int, list[int]] = {}
    for r, img in enumerate(truth.image_ids.tolist()):
        if truth.v[r].any():
            by_image.setdefault(img, []).append(r)
    for det in np.argsort(-results.scores, kind="stable"):
        free = [r for r in by_image.get(int(results.image_ids[det]), []) if matched[r] < 0]
        if not free:
            continue
        sims = [oks(results.xy[det], truth.xy[r], truth.v[r], truth.area[r]) for r in free]
        matched[free[int(np.argmax(sims))]] = det
    return matched


def _ap(truth: KeypointTruth, results: KeypointResults, keep: np.ndarray) -> float | None:
    """COCOeval's OKS AP with only the keypoints ``keep`` labelled; None: none are."""
    if not keep.any():
        return None
    gt = subset_coco(truth, keep)
    with contextlib.redirect_stdout(io.StringIO()):
        dt = gt.loadRes([dict(e) for e in results.entries])
        ev = COCOeval(gt, dt, iouType="keypoints")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    ap = float(ev.stats[0])
    return None if ap < 0 else ap


@dataclass(frozen=True)
class KeypointScores:
    """One model's 2D scores; every dict is keyed by :data:`SUBSETS`."""

    name: str
    path: Path
    annotations: int
    unmatched: int
    keypoints: dict[str, int]  # scored keypoints (of matched annotations)
    ap: dict[str, float | None]
    pck: dict[str, dict[str, float | None]]  # "0.05" / "0.2" -> subset -> share
    nme: dict[str, float | None]

    def to_dict(self) -> dict:
        return self.__dict__ | {"path": str(self.path)}


def score_keypoints(results: KeypointResults, truth: KeypointTruth) -> KeypointScores:
    """OKS AP, PCK and NME of one results file (module doc)."""
    rows = match(results, truth)
    ok = rows >= 0
    dist = np.full(truth.v.shape, np.nan)
    dist[ok] = np.linalg.norm(results.xy[rows[ok]] - truth.xy[ok], axis=2)
    w, h = truth.bbox[:, 2], truth.bbox[:, 3]
    pck_norm = np.maximum(w, h)[:, None]
    nme_norm = np.sqrt(w * h)[:, None]
    counts, ap, nme = {}, {}, {}
    pck: dict[str, dict[str, float | None]] = {str(a): {} for a in PCK_THRESHOLDS}
    for subset in SUBSETS:
        mask = subset_mask(truth.v, subset)
        scored = mask & ok[:, None]
        counts[subset] = int(scored.sum())
        ap[subset] = _ap(truth, results, mask)
        d = dist[scored]
        for a in PCK_THRESHOLDS:
            within = d <= a * np.broadcast_to(pck_norm, dist.shape)[scored]
            pck[str(a)][subset] = float(within.mean()) if d.size else None
        nme[subset] = (
            float((d / np.broadcast_to(nme_norm, dist.shape)[scored]).mean()) if d.size else None
        )
    return KeypointScores(
        name=results.name,
        path=results.path,
        annotations=len(truth.ids),
        unmatched=int((~ok & truth.v.any(axis=1)).sum()),
        keypoints=counts,
        ap=ap,
        pck=pck,
        nme=nme,
    )
