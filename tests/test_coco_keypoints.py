"""2D keypoints: ``farm export --coco-keypoints`` and ``farm eval`` on COCO keypoint
results; the export's occlusion diversity (``occlusion.per_joint``,
``occlusion.distinct_sets``).

On the real tiny farm run of ``test_export.py`` (real Blender jobs, their masks and
labels.npz). Every number is checked against a computation of its own here: the
HybrIK file's joints and labels, the masks read with cv2, COCOeval called directly,
PCK and NME in plain numpy.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from farm_testing import copy_dataset_root, raw_sequence
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval
from test_export import PAIR, FarmRun, _export, farm_run  # noqa: F401 - the fixture
from typer.testing import CliRunner

from farm.cli import app
from farm.dataset.smpl_layout import JOINT_NAMES
from farm.evaluate import annotation_file
from farm.export import ComputedSource, ExportOptions, GroundTruthInputs
from farm.export.coco_keypoints import flat_keypoints, visibility
from farm.export.layout import INDEX_FILE, STATS_FILE, coco_keypoints_file
from farm.labels.coco_points import COCO_KEYPOINTS, FACE_VERTICES, LIMB_JOINTS

pytestmark = pytest.mark.blender

MMPOSE_IMAGE_FIELDS = ("id", "file_name", "width", "height")
MMPOSE_ANN_FIELDS = ("id", "image_id", "category_id", "iscrowd", "keypoints", "num_keypoints",
                     "bbox", "area")  # fmt: skip


@pytest.fixture(scope="module")
def coco_export(farm_run, tmp_path_factory) -> Path:  # noqa: F811 - the imported fixture
    out = tmp_path_factory.mktemp("coco") / "BlanketGen-3DPW"
    _export(farm_run, out, options=ExportOptions(coco_keypoints=True))
    return out


def _load(path: Path) -> dict:
    return json.loads(path.read_text())


def _kps(ann: dict) -> np.ndarray:
    return np.asarray(ann["keypoints"], dtype=np.float64).reshape(17, 3)


def _pairs(out: Path, split: str = "test") -> list[tuple[dict, dict, dict]]:
    """(COCO keypoint annotation, the HybrIK file's annotation of the same id, image)."""
    coco = _load(coco_keypoints_file(out, split))
    hybrik = {a["id"]: a for a in _load(annotation_file(out, split))["annotations"]}
    images = {i["id"]: i for i in coco["images"]}
    assert set(hybrik) == {a["id"] for a in coco["annotations"]}
    return [(a, hybrik[a["id"]], images[a["image_id"]]) for a in coco["annotations"]]


# --- the file --------------------------------------------------------------------------------


def test_keypoints_file_loads_in_pycocotools_with_mmpose_fields(farm_run, coco_export) -> None:  # noqa: F811
    for split in ("test", "train"):
        path = coco_keypoints_file(coco_export, split)
        db = COCO(str(path))
        assert db.anns and db.imgs
        (cat,) = db.loadCats(db.getCatIds())
        assert cat["id"] == 1 and cat["name"] == "person"
        assert cat["keypoints"] == list(COCO_KEYPOINTS) and len(cat["keypoints"]) == 17
        assert cat["keypoints"][0] == "nose" and cat["keypoints"][-1] == "right_ankle"
        assert len(cat["skeleton"]) == 19
        assert all(1 <= k <= 17 for pair in cat["skeleton"] for k in pair)
        for img in db.imgs.values():
            assert all(k in img for k in MMPOSE_IMAGE_FIELDS)
            im = cv2.imread(str(coco_export / img["file_name"]))  # relative to the export
            assert im is not None and (im.shape[1], im.shape[0]) == (img["width"], img["height"])
        for ann in db.anns.values():
            assert all(k in ann for k in MMPOSE_ANN_FIELDS)
            assert ann["category_id"] == 1 and ann["iscrowd"] == 0
            kps = _kps(ann)
            assert set(kps[:, 2].tolist()) <= {0.0, 1.0, 2.0}
            assert ann["num_keypoints"] == int((kps[:, 2] > 0).sum())
            assert (kps[kps[:, 2] == 0] == 0).all()  # unlabelled: [0, 0, 0]
            x, y, w, h = ann["bbox"]
            assert ann["area"] == pytest.approx(w * h, abs=1e-3)
    # The HybrIK files are what they were without the option.
    plain = coco_export.parent / "plain"
    _export(farm_run, plain)
    for split in ("test", "train"):
        assert (
            annotation_file(plain, split).read_bytes()
            == annotation_file(coco_export, split).read_bytes()
        )
        assert not coco_keypoints_file(plain, split).exists()


def _blanket(frame: Path) -> np.ndarray:
    """A frame's blanket pixels: its mask's alpha above one half."""
    alpha = cv2.imread(str(frame.parent / "masks" / f"{frame.stem}.png"), cv2.IMREAD_UNCHANGED)
    if alpha.ndim == 3:
        alpha = alpha[..., -1] if alpha.shape[2] == 4 else alpha[..., 0]
    return alpha.astype(np.float64) / np.iinfo(alpha.dtype).max > 0.5


def test_keypoints_are_the_smpl_joints_and_flags_the_joint_labels(coco_export) -> None:
    """Limb keypoints: the HybrIK file's projected SMPL joints and their per-joint
    occlusion bits. Face keypoints: v = 1 exactly where the frame's mask (read here with
    cv2) has blanket at the keypoint's pixel."""
    limb = list(LIMB_JOINTS)
    joints = [LIMB_JOINTS[k] for k in limb]
    face = list(FACE_VERTICES)
    occluded_seen = 0
    for ann, ref, img in _pairs(coco_export):
        kps = _kps(ann)
        occ = np.asarray(ref["smpl_joint_occluded"], dtype=bool)[joints]
        inside = np.asarray(ref["smpl_joint_in_image"], dtype=bool)[joints]
        expected_v = np.where(inside, np.where(occ, 1, 2), 0)
        np.testing.assert_array_equal(kps[limb, 2], expected_v)
        uv = np.asarray(ref["smpl_joint_img"])[joints, :2]
        np.testing.assert_allclose(kps[limb, :2][inside], uv[inside], atol=2e-3)
        assert ann["occluded"] == ref["occluded"] and ann["bbox"] == ref["bbox"]
        blanket = _blanket(coco_export / img["file_name"])
        sx, sy = blanket.shape[1] / img["width"], blanket.shape[0] / img["height"]
        for k in face:
            x, y, v = kps[k]
            assert v in (1, 2)  # the sample's faces stay inside the frame
            col, row = int(np.floor((x + 0.5) * sx)), int(np.floor((y + 0.5) * sy))
            assert (v == 1) == bool(blanket[row, col]), (ann["id"], COCO_KEYPOINTS[k])
        occluded_seen += int((kps[:, 2] == 1).sum())
    assert occluded_seen > 0  # the blanket hides some keypoints


def test_keypoints_outside_the_image_get_v0(farm_run, tmp_path) -> None:  # noqa: F811
    """Move the camera's principal point so the people leave the frame in part: the
    labels are computed again (the inputs changed) and every keypoint outside the image
    gets v = 0 and [0, 0, 0]."""
    data = raw_sequence(farm_run.sample, PAIR)
    k = np.asarray(data["cam_intrinsics"], dtype=np.float64).copy()
    k[0, 2] *= 1.9  # the principal point near the right edge: the people move right
    data["cam_intrinsics"] = k
    copy_dataset_root(farm_run.sample, tmp_path, data, PAIR)
    out = tmp_path / "export"
    source = ComputedSource(GroundTruthInputs(dataset_root=tmp_path / "3DPW"))
    _export(farm_run, out, source=source, options=ExportOptions(coco_keypoints=True))
    limb = list(LIMB_JOINTS)
    joints = [LIMB_JOINTS[j] for j in limb]
    outside = 0
    for ann, ref, img in _pairs(out):
        kps = _kps(ann)
        uv = np.asarray(ref["smpl_joint_img"])[joints, :2]
        col, row = np.floor(uv[:, 0] + 0.5), np.floor(uv[:, 1] + 0.5)
        off = (col < 0) | (col >= img["width"]) | (row < 0) | (row >= img["height"])
        np.testing.assert_array_equal(kps[limb, 2] == 0, off)
        assert (kps[limb][off] == 0).all()
        assert ann["num_keypoints"] == int((kps[:, 2] > 0).sum())
        outside += int(off.sum())
    assert outside > 0, "the shifted camera should push some keypoints out of the frame"


def test_visibility_flags_and_flat_layout() -> None:
    in_image = np.array([True, True, False])
    occluded = np.array([False, True, True])
    np.testing.assert_array_equal(visibility(in_image, occluded), [2, 1, 0])
    uv = np.array([[1.23456, 2.0], [3.0, 4.0], [5.0, 6.0]])
    flat = flat_keypoints(uv, np.array([2, 1, 0]))
    np.testing.assert_allclose(flat, [1.235, 2.0, 2, 3.0, 4.0, 1, 0, 0, 0])


# --- farm eval on 2D predictions ---------------------------------------------------------------


def _results(out: Path, noise_px: float = 0.0, seed: int = 0) -> list[dict]:
    """The ground truth as COCO keypoint results, each keypoint moved by Gaussian noise."""
    rng = np.random.default_rng(seed)
    res = []
    for ann in _load(coco_keypoints_file(out, "test"))["annotations"]:
        kps = _kps(ann)
        kps[:, :2] += rng.normal(scale=noise_px, size=(17, 2)) if noise_px else 0.0
        kps[:, 2] = 1.0  # a model's confidence
        res.append({"image_id": ann["image_id"], "category_id": 1,
                    "keypoints": kps.ravel().tolist(), "score": 0.9})  # fmt: skip
    return res


def _cocoeval_ap(gt_path: Path, results: list[dict]) -> float:
    gt = COCO(str(gt_path))
    ev = COCOeval(gt, gt.loadRes(results), iouType="keypoints")
    ev.evaluate()
    ev.accumulate()
    ev.summarize()
    return float(ev.stats[0])


def test_cocoeval_of_the_ground_truth_is_one_and_of_noise_less(coco_export) -> None:
    gt = coco_keypoints_file(coco_export, "test")
    assert _cocoeval_ap(gt, _results(coco_export)) == pytest.approx(1.0)
    assert _cocoeval_ap(gt, _results(coco_export, noise_px=4.0)) < 0.95


def _independent(out: Path, results: list[dict]) -> dict:
    """PCK and NME per subset in plain numpy: each result is its annotation's (the
    results are in the annotations' order)."""
    anns = _load(coco_keypoints_file(out, "test"))["annotations"]
    gt = np.array([_kps(a) for a in anns])
    pred = np.array([r["keypoints"] for r in results]).reshape(-1, 17, 3)
    box = np.array([a["bbox"] for a in anns])
    d = np.hypot(*(pred[..., :2] - gt[..., :2]).transpose(2, 0, 1))
    longest = np.maximum(box[:, 2], box[:, 3])[:, None].repeat(17, 1)
    scale = np.sqrt(box[:, 2] * box[:, 3])[:, None].repeat(17, 1)
    out_ = {}
    for subset, m in (("all", gt[..., 2] > 0), ("visible", gt[..., 2] == 2),
                      ("occluded", gt[..., 2] == 1)):  # fmt: skip
        out_[subset] = {
            "n": int(m.sum()),
            "0.05": float((d[m] <= 0.05 * longest[m]).mean()),
            "0.2": float((d[m] <= 0.2 * longest[m]).mean()),
            "nme": float((d[m] / scale[m]).mean()),
        }
    return out_


def test_farm_eval_prints_pck_and_nme_split_by_occlusion(coco_export, tmp_path) -> None:
    exact, noisy = tmp_path / "exact.json", tmp_path / "noisy.json"
    exact.write_text(json.dumps(_results(coco_export)))
    noisy_results = _results(coco_export, noise_px=3.0, seed=1)
    noisy.write_text(json.dumps(noisy_results))
    scores = tmp_path / "scores.json"
    res = CliRunner().invoke(
        app,
        ["eval", str(exact), str(noisy), "--gt", str(coco_export), "--json-out", str(scores)],
        env={"COLUMNS": "200"},
    )
    assert res.exit_code == 0, res.output
    for text in ("OKS AP", "PCK@0.05", "PCK@0.2", "NME", "visible (v=2)",
                 "under the blanket (v=1)"):  # fmt: skip
        assert text in res.output
    exact_scores, noisy_scores = json.loads(scores.read_text())["models"]
    for subset in ("all", "visible", "occluded"):
        assert exact_scores["ap"][subset] == pytest.approx(1.0)
        assert exact_scores["pck"]["0.05"][subset] == 1.0 and exact_scores["nme"][subset] == 0.0
    want = _independent(coco_export, noisy_results)
    assert noisy_scores["unmatched"] == 0
    assert want["occluded"]["n"] > 0 and want["visible"]["n"] > 0
    for subset, w in want.items():
        assert noisy_scores["keypoints"][subset] == w["n"]
        assert noisy_scores["pck"]["0.05"][subset] == pytest.approx(w["0.05"], abs=1e-12)
        assert noisy_scores["pck"]["0.2"][subset] == pytest.approx(w["0.2"], abs=1e-12)
        assert noisy_scores["nme"][subset] == pytest.approx(w["nme"], rel=1e-9)
        assert noisy_scores["ap"][subset] < 1.0
    assert noisy_scores["ap"]["all"] == pytest.approx(
        _cocoeval_ap(coco_keypoints_file(coco_export, "test"), noisy_results)
    )
    # The row of the occluded subset shows the independent PCK@0.05 in %.
    assert f"{100 * want['occluded']['0.05']:.2f}" in res.output


def test_farm_eval_names_bad_2d_input(coco_export, tmp_path) -> None:
    good = _results(coco_export)
    cases = {
        "short": ([dict(good[0], keypoints=good[0]["keypoints"][:-3])], r"\[0\]\.keypoints.*51"),
        "unknown image": ([dict(good[0], image_id=7)], r"\[0\]\.image_id.*another split"),
        "no score": ([{k: v for k, v in good[0].items() if k != "score"}], r"\[0\]\.score"),
        "category": ([dict(good[0], category_id=2)], r"\[0\]\.category_id.*1 \(person\)"),
    }
    for name, (doc, pattern) in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.json"
        path.write_text(json.dumps(doc))
        res = CliRunner().invoke(app, ["eval", str(path), "--gt", str(coco_export)],
                                 env={"COLUMNS": "400"})  # fmt: skip
        assert res.exit_code != 0, name
        assert str(path) in res.output and re.search(pattern, res.output), res.output
    no_file = tmp_path / "export-without-keypoints"
    (no_file / "json").mkdir(parents=True)
    ok = tmp_path / "ok.json"
    ok.write_text(json.dumps(good))
    res = CliRunner().invoke(app, ["eval", str(ok), "--gt", str(no_file)], env={"COLUMNS": "400"})
    assert res.exit_code != 0 and "--coco-keypoints" in res.output
    # A predictions path that is a folder: named, no traceback.
    res = CliRunner().invoke(app, ["eval", str(tmp_path), "--gt", str(coco_export)],
                             env={"COLUMNS": "400"})  # fmt: skip
    assert res.exit_code != 0 and str(tmp_path) in res.output, res.output
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    # Ground truth whose annotation lacks its id, or whose box is empty (PCK and NME
    # divide by it): the file and the field are named.
    truth = _load(coco_keypoints_file(coco_export, "test"))
    for name, change, pattern in (
        ("no id", lambda a: a.pop("id"), r"annotations\[0\]\.id.*an integer"),
        ("empty box", lambda a: a.update(bbox=[1, 2, 0, 30]), r"\.bbox.*positive width"),
    ):
        broken = tmp_path / name.replace(" ", "_")
        doc = json.loads(json.dumps(truth))
        change(doc["annotations"][0])
        path = coco_keypoints_file(broken, "test")
        path.parent.mkdir(parents=True)
        path.write_text(json.dumps(doc))
        res = CliRunner().invoke(app, ["eval", str(ok), "--gt", str(broken)],
                                 env={"COLUMNS": "400"})  # fmt: skip
        assert res.exit_code != 0, name
        assert str(path) in res.output and re.search(pattern, res.output), res.output


# --- occlusion diversity in stats.json -----------------------------------------------------------


def _expected_occlusion(out: Path, split: str) -> tuple[dict, int, int]:
    anns = [a for a in _load(annotation_file(out, split))["annotations"] if a["occluded"]]
    bits = np.array([a["smpl_joint_occluded"] for a in anns], dtype=bool)
    shares = {name: round(float(bits[:, j].mean()), 4) for j, name in enumerate(JOINT_NAMES)}
    return shares, len({tuple(row) for row in bits.tolist()}), len(anns)


def test_stats_per_joint_occlusion_and_distinct_sets(farm_run, coco_export) -> None:  # noqa: F811
    stats = _load(coco_export / STATS_FILE)
    for split in ("test", "train"):
        occ = stats["splits"][split]["occlusion"]
        shares, distinct, n = _expected_occlusion(coco_export, split)
        assert occ["blanket_annotations"] == n > 0
        assert occ["per_joint"] == shares
        assert occ["distinct_sets"] == distinct >= 1
    assert stats["splits"]["validation"]["occlusion"]["distinct_sets"] == 0
    total = stats["total"]["occlusion"]
    assert total["blanket_annotations"] == sum(
        stats["splits"][s]["occlusion"]["blanket_annotations"] for s in ("test", "train")
    )
    assert total["distinct_sets"] >= max(
        stats["splits"][s]["occlusion"]["distinct_sets"] for s in ("test", "train")
    )
    # An index written before the counts were kept: they come from the records, the same.
    index_path = coco_export / INDEX_FILE
    index = _load(index_path)
    for v in index["videos"].values():
        v.pop("joint_occlusion")
    index_path.write_text(json.dumps(index))
    report = _export(farm_run, coco_export, options=ExportOptions(coco_keypoints=True))
    assert report.unchanged == len(farm_run.videos) and not report.written
    assert _load(coco_export / STATS_FILE)["splits"] == stats["splits"]
    assert all("joint_occlusion" in v for v in _load(index_path)["videos"].values())
