"""COCO keypoint records of a video (``farm export --coco-keypoints``), for 2D pose models.

The HybrIK file is 3D; 2D models (mmpose's ``CocoDataset``, ViTPose) train on COCO's
``person_keypoints`` format. So the export can also write, per split,
``json/3DPW_<split>_coco_keypoints.json`` (:func:`farm.export.layout.coco_keypoints_file`):

- ``images[]``: ``id`` (the HybrIK file's image id), ``file_name`` relative to the
  export folder (``<split>/<sequence>/<video>/image_XXXXX.jpg``: mmpose's
  ``data_root`` is the export, its image prefix empty), ``width``, ``height``, and
  ``video`` / ``sequence`` / ``frame_idx`` for people;
- ``annotations[]``: the HybrIK file's annotation ids and subjects (the same rule:
  :func:`farm.export.computed_source.has_annotation`), ``category_id`` 1, ``iscrowd``
  0, ``keypoints`` as 17 flat ``[x, y, v]`` in COCO's order, ``num_keypoints`` (those
  with ``v > 0``), ``bbox`` (the projected mesh's box, as in the HybrIK file) and
  ``area``, plus ``person_id`` and ``occluded`` (the subject under the blanket);
- ``categories[]``: one person category with COCO's ``keypoints`` names and
  ``skeleton``.

``v`` is what COCO's flag means, from the farm's exact labels: 2 visible, 1 in the
image but under the blanket (its alpha-mask pixel), 0 outside the image or behind
the camera, written as ``[0, 0, 0]`` as COCO writes unlabelled points. The points come
from the SMPL body (:mod:`farm.labels.coco_points`: which joint or vertex is which).

``area`` is the box's ``w * h``: COCO's area is the segmentation's, which a rendered
body would give, but the farm rasterizes the silhouette only where the blanket is
near it; the box is defined for every annotation. OKS (``s**2 = area``) is then a
little more lenient than on COCO's own annotations, the same way for every model.
"""

from __future__ import annotations

import numpy as np

from farm.dataset.threedpw import IMAGE_PATTERN
from farm.export import annotations as ann_mod
from farm.export.computed_source import has_annotation
from farm.export.sources import VideoRecords
from farm.labels.coco_points import COCO_KEYPOINTS, coco_points
from farm.labels.compute import reference_labels
from farm.labels.ground_truth import GroundTruthInputs
from farm.storage.finished_videos import VideoEntry

#: COCO's skeleton: pairs of 1-based keypoint indices (``person_keypoints_*.json``).
SKELETON: tuple[tuple[int, int], ...] = (
    (16, 14), (14, 12), (17, 15), (15, 13), (12, 13), (6, 12), (7, 13), (6, 7), (6, 8),
    (7, 9), (8, 10), (9, 11), (2, 3), (1, 2), (1, 3), (2, 4), (3, 5), (4, 6), (5, 7),
)  # fmt: skip
CATEGORY = {
    "id": 1,
    "name": "person",
    "supercategory": "person",
    "keypoints": list(COCO_KEYPOINTS),
    "skeleton": [list(pair) for pair in SKELETON],
}
#: COCO's visibility flags.
V_OUTSIDE, V_OCCLUDED, V_VISIBLE = 0, 1, 2
#: Decimals kept for keypoint pixels (1e-3 px).
PIXEL_DECIMALS = 3


def visibility(in_image: np.ndarray, occluded: np.ndarray) -> np.ndarray:
    """COCO's ``v`` per keypoint: 0 outside the image, 1 under the blanket, 2 visible."""
    return np.where(in_image, np.where(occluded, V_OCCLUDED, V_VISIBLE), V_OUTSIDE)


def flat_keypoints(uv: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(..., 17, 2) pixels and (..., 17) flags as COCO's flat (..., 51) ``[x, y, v]``;
    points with ``v == 0`` become ``[0, 0, 0]``."""
    xy = np.where((v > 0)[..., None], np.round(uv, PIXEL_DECIMALS), 0.0)
    return np.concatenate([xy, v[..., None].astype(np.float64)], axis=-1).reshape(*v.shape[:-1], -1)


def video_keypoints(
    dataset: GroundTruthInputs, entry: VideoEntry, slot: int, rel_dir: str
) -> VideoRecords:
    """One video's COCO keypoint images and annotations (module doc); ``rel_dir`` is
    its folder in the export. Needs smplx (``BodiesNotHere`` in a forked worker)."""
    ref = reference_labels(dataset, entry, strict=True)
    labels = ref.labels
    assert labels is not None
    points = {p.person: p for p in coco_points(dataset, entry, labels)}
    width, height = labels.image_size
    out = VideoRecords()
    per_subject = []
    for s in labels.subjects:
        p = points[s.person]
        v = visibility(p.in_image, p.occluded)
        kps = flat_keypoints(p.uvd[..., :2], v)
        kps_lists = [[int(x) if i % 3 == 2 else x for i, x in enumerate(r)] for r in kps.tolist()]
        per_subject.append((s, kps_lists, (v > 0).sum(axis=1).tolist(), ann_mod.rounded(s.bbox)))
    for row, frame in enumerate(entry.frames):
        img_id = ann_mod.image_id(slot, frame)
        src_name = IMAGE_PATTERN.format(frame=labels.source_frames[row])
        out.images.append(
            {
                "id": img_id, "file_name": f"{rel_dir}/{src_name}", "width": int(width),
                "height": int(height), "video": entry.video, "sequence": entry.sequence,
                "frame_idx": int(frame),
            }
        )  # fmt: skip
        for s, kps, counts, boxes in per_subject:
            if not has_annotation(entry, s, row):
                continue
            bbox = boxes[row]
            out.annotations.append(
                {
                    "id": ann_mod.annotation_id(img_id, s.person), "image_id": img_id,
                    "category_id": 1, "iscrowd": 0, "keypoints": kps[row],
                    "num_keypoints": int(counts[row]), "bbox": bbox,
                    "area": round(float(bbox[2] * bbox[3]), 3), "person_id": int(s.person),
                    "occluded": s.person == entry.subject,
                }
            )  # fmt: skip
    return out
