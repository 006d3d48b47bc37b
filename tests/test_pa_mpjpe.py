"""PA-MPJPE: exact invariances, agreement with an independent Procrustes, file checks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import procrustes as scipy_procrustes
from scipy.spatial.transform import Rotation

from farm.errors import DataError
from farm.evaluate import (
    H36M_TO_LSP14,
    annotation_file,
    load_ground_truth,
    load_predictions,
    pa_joint_errors,
    pa_mpjpe_mm,
    procrustes_align,
    write_predictions,
)
from farm.evaluate.ground_truth import GroundTruth
from farm.evaluate.scores import score


def _poses(n: int, j: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.normal(scale=0.3, size=(n, j, 3))


def _similar(gt: np.ndarray, seed: int = 1) -> np.ndarray:
    """Each pose scaled, rotated (proper rotations) and shifted differently."""
    rng = np.random.default_rng(seed)
    n = len(gt)
    rot = Rotation.random(n, random_state=seed).as_matrix()
    scale = rng.uniform(0.2, 5.0, size=n)
    shift = rng.normal(scale=3.0, size=(n, 1, 3))
    return scale[:, None, None] * np.einsum("nij,nkj->nki", rot, gt) + shift


def test_zero_for_scaled_rotated_shifted_copies() -> None:
    gt = _poses(200, 14)
    pred = _similar(gt)
    assert np.abs(pa_joint_errors(pred, gt)).max() < 1e-9
    assert pa_mpjpe_mm(pred, gt) < 1e-6
    # ... but not for a mirror image, which no proper rotation produces.
    mirrored = gt * np.array([-1.0, 1.0, 1.0])
    assert pa_mpjpe_mm(mirrored, gt) > 10.0


def _independent(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per-joint errors from scipy's Kabsch (Rotation.align_vectors) and its own scale."""
    out = np.empty(pred.shape[:2])
    for n in range(len(pred)):
        a = gt[n] - gt[n].mean(axis=0)
        b = pred[n] - pred[n].mean(axis=0)
        rot, _ = Rotation.align_vectors(a, b)
        rb = rot.apply(b)
        s = float((a * rb).sum() / (rb * rb).sum())
        out[n] = np.linalg.norm(s * rb - a, axis=1)
    return out


def test_matches_independent_procrustes_on_noisy_predictions() -> None:
    gt = _poses(100, 24, seed=3)
    noisy = _similar(gt + np.random.default_rng(4).normal(scale=0.05, size=gt.shape), seed=5)
    ours = pa_joint_errors(noisy, gt)
    assert ours.mean() > 0.01  # the noise is really there
    np.testing.assert_allclose(ours, _independent(noisy, gt), atol=1e-10)
    # scipy.spatial.procrustes standardises both sets; its disparity is the sum of
    # squared errors after aligning onto the unit-norm truth.
    for n in range(5):
        _, _, disparity = scipy_procrustes(gt[n], noisy[n])
        a = gt[n] - gt[n].mean(axis=0)
        ours_disp = float((ours[n] ** 2).sum() / (a * a).sum())
        assert ours_disp == pytest.approx(disparity, rel=1e-9)


def test_single_pose_and_shape_errors() -> None:
    gt = _poses(1, 17)[0]
    assert procrustes_align(gt * 2 + 1, gt).shape == (17, 3)
    with pytest.raises(ValueError):
        procrustes_align(gt, gt[:16])
    degenerate = np.zeros_like(gt)
    assert np.isfinite(pa_joint_errors(degenerate, gt)).all()


def _gt(n: int = 6) -> tuple[GroundTruth, np.ndarray]:
    rng = np.random.default_rng(7)
    h36m = rng.normal(scale=0.3, size=(n, 17, 3))
    occ = np.arange(n) % 2 == 0
    jocc = rng.random((n, 24)) < 0.3
    hocc = rng.random((n, 17)) < 0.3
    return GroundTruth(
        source=Path("gt.json"),
        ids=np.arange(100, 100 + n, dtype=np.int64),
        occluded=occ,
        lsp14=h36m[:, list(H36M_TO_LSP14)],
        smpl24=rng.normal(scale=0.3, size=(n, 24, 3)),
        lsp14_joint_occluded=hocc[:, list(H36M_TO_LSP14)],
        smpl24_joint_occluded=jocc,
    ), h36m


def test_scores_split_by_subject_and_joint_occlusion(tmp_path: Path) -> None:
    gt, h36m = _gt()
    noise = np.random.default_rng(8).normal(scale=0.02, size=(len(gt), 24, 3))
    pred_smpl = gt.smpl24 + noise
    path = tmp_path / "p.json"
    # Shuffled order: matching is by id, not by position.
    order = np.random.default_rng(9).permutation(len(gt))
    write_predictions(path, gt.ids[order], h36m17=_similar(h36m)[order], smpl24=pred_smpl[order])
    s = score(load_predictions(path), gt)
    assert s.sets["lsp14"].all_mm == pytest.approx(0.0, abs=1e-3)  # h36m: exact copies
    err = pa_joint_errors(pred_smpl, gt.smpl24) * 1000
    smpl = s.sets["smpl24"]
    assert smpl.occluded_mm == pytest.approx(err[gt.occluded].mean(), abs=1e-3)
    assert smpl.unoccluded_mm == pytest.approx(err[~gt.occluded].mean(), abs=1e-3)
    assert smpl.occluded_joints_mm == pytest.approx(err[gt.smpl24_joint_occluded].mean(), abs=1e-3)
    j = 5
    hidden = gt.smpl24_joint_occluded[:, j]
    assert smpl.per_joint_occluded_n[j] == hidden.sum()
    if hidden.any():
        assert smpl.per_joint_occluded_mm[j] == pytest.approx(err[hidden, j].mean(), abs=1e-3)


def _doc(preds: dict) -> dict:
    return {
        "format": "blanketgen-predictions",
        "version": 1,
        "joint_sets": ["smpl24"],
        "predictions": preds,
    }


@pytest.mark.parametrize(
    ("mutate", "key", "text"),
    [
        (lambda d: d["predictions"].pop("101"), "predictions", "missing, e.g. 101"),
        (
            lambda d: d["predictions"].__setitem__("999", d["predictions"]["100"]),
            "predictions",
            "unknown ids, e.g. 999",
        ),
        (
            lambda d: d["predictions"]["102"]["smpl24"].pop(),
            "predictions.102.smpl24",
            "shape (23, 3)",
        ),
        (
            lambda d: d["predictions"]["103"]["smpl24"][4].__setitem__(1, float("nan")),
            "predictions.103.smpl24",
            "NaN",
        ),
        (lambda d: d["predictions"]["104"].pop("smpl24"), "predictions.104.smpl24", "missing"),
        (lambda d: d.__setitem__("joint_sets", ["smpl29"]), "joint_sets", "smpl29"),
        (lambda d: d.__setitem__("format", "x"), "format", "'x'"),
    ],
)
def test_mismatched_predictions_are_named(tmp_path: Path, mutate, key: str, text: str) -> None:
    gt, _ = _gt()
    doc = _doc({str(i): {"smpl24": gt.smpl24[k].tolist()} for k, i in enumerate(gt.ids)})
    mutate(doc)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(DataError) as err:
        score(load_predictions(path), gt)
    assert err.value.file == str(path)
    assert err.value.key == key
    assert text in str(err.value)


def _split_file(tmp_path: Path, anns: list[dict]) -> Path:
    path = annotation_file(tmp_path, "test")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"images": [], "annotations": anns}))
    return tmp_path


def _gt_ann(i: int, **extra) -> dict:
    rng = np.random.default_rng(i)
    return {
        "id": i,
        "h36m_joints": rng.normal(size=(17, 3)).tolist(),
        "smpl_joint_cam": rng.normal(size=(24, 3)).tolist(),
        "bbox": [1, 2, 3, 4],
        **extra,
    }


def test_ground_truth_reads_the_scored_fields_of_an_export(tmp_path: Path) -> None:
    anns = [_gt_ann(3, occluded=True, smpl_joint_occluded=[1] * 24), _gt_ann(1)]
    gt = load_ground_truth(_split_file(tmp_path, anns), "test")
    assert gt.ids.tolist() == [1, 3] and gt.occluded.tolist() == [False, True]
    assert np.array_equal(gt.smpl24[1], np.array(anns[0]["smpl_joint_cam"]))
    assert np.array_equal(gt.lsp14[0], np.array(anns[1]["h36m_joints"])[list(H36M_TO_LSP14)])
    assert gt.smpl24_joint_occluded.sum(axis=1).tolist() == [0, 24]  # absent: unoccluded
    assert not gt.lsp14_joint_occluded.any()


@pytest.mark.parametrize(
    ("anns", "key", "text"),
    [
        ([_gt_ann(1), {"id": 2, "smpl_joint_cam": []}], "annotations[id=2].h36m_joints", "missing"),
        ([_gt_ann(1, h36m_joints=[[0, 0, 0]])], "annotations[id=1].h36m_joints", "(17, 3)"),
        (
            [_gt_ann(1, smpl_joint_cam=[["a"] * 3] * 24)],
            "annotations[id=1].smpl_joint_cam",
            "numbers",
        ),
        ([_gt_ann(1), {"h36m_joints": []}], "annotations[1].id", "missing required field"),
        ([_gt_ann(1), _gt_ann(1)], "annotations[].id", "unique"),
        ([], "annotations", "at least one"),
    ],
)
def test_ground_truth_errors_name_the_annotation(tmp_path: Path, anns, key: str, text: str) -> None:
    with pytest.raises(DataError) as err:
        load_ground_truth(_split_file(tmp_path, anns), "test")
    assert err.value.key == key and text in str(err.value), str(err.value)
