"""The export: HybrIK's loader contract, camera-frame geometry, occlusion labels,
exclusions, statistics and incremental re-export, on one real tiny farm run.

The farm output is made once per module by real Blender jobs (cloth + Cycles, tiny
settings) through ``execute_job`` and promoted into the output layout, exactly as a
worker does: two videos of the two-person test sequence (one per subject) and one of
the one-person train sequence.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from farm_testing import start_redis, tiny_run, verify_checksums
from pycocotools.coco import COCO
from typer.testing import CliRunner

from farm.cli import app
from farm.dataset.body import BodyModel
from farm.dataset.threedpw import load_sequence, sequence_path
from farm.errors import DataError
from farm.evaluate import annotation_file, load_ground_truth, pa_mpjpe_mm, write_predictions
from farm.export import (
    ComputedSource,
    ExportOptions,
    GroundTruthInputs,
    HybrikJsonSource,
    JsonExclusions,
    LedgerExclusions,
    Verdict,
    export,
    write_exclusions,
)
from farm.labels.labels_file import LABELS_FILE, read_labels
from farm.labels.occlusion import rasterize_silhouette
from farm.scheduler.plan import make_job
from farm.storage.layout import promote, read_manifest, staging_dir
from farm.storage.roots import LocalRoot
from farm.storage.run_roots import record_run_roots
from farm.worker.execute import execute_job

pytestmark = pytest.mark.blender

PAIR = "courtyard_pair_00"
SOLO = "outdoors_solo_00"
JOBS = (("test", PAIR, 0, 0, 3), ("test", PAIR, 1, 9, 3), ("train", SOLO, 0, 0, 2))


@dataclass(frozen=True)
class FarmRun:
    root: Path  # farm output root
    sample: object
    run: object  # RunSettings
    jobs: list  # PlannedJob
    videos: dict[str, Path]  # "<split>/<video>" -> promoted folder


@pytest.fixture(scope="module")
def farm_run(sample_root, tmp_path_factory) -> FarmRun:
    root = tmp_path_factory.mktemp("farm")
    run = tiny_run("exp", sample_root.dataset_root, sample_root.smpl_dir, root)
    jobs, videos = [], {}
    for split, seq, subject, start, frames in JOBS:
        n = load_sequence(sequence_path(sample_root.dataset_root, split, seq)).n_frames
        job = make_job(run, split, seq, subject, start, start + frames, n)
        if seq == SOLO:  # the tiny cloth would count as fallen off at once: keep 2 frames
            scene = job.spec.scene.model_copy(update={"falloff_threshold_m": 2.0})
            job = dataclasses.replace(job, spec=job.spec.model_copy(update={"scene": scene}))
        result = execute_job(job.spec, staging_dir(root, job.spec.video_name, "t"))
        assert result.ok and len(result.frames_written) == frames, result
        record_run_roots(LocalRoot(root), job.spec)  # as the worker does before promoting
        assert promote(staging_dir(root, job.spec.video_name, "t"), job.output)
        jobs.append(job)
        videos[f"{split}/{job.spec.video_name}"] = job.output
    return FarmRun(root, sample_root, run, jobs, videos)


def _farm_scratch(folder: str, names: list[str]) -> set[str]:
    """What a copy of a farm root leaves out: the farm's scratch (work folders, logs,
    Redis), not the runs' recorded roots."""
    return {"work", "logs", "redis"} & set(names) if Path(folder).name == ".farm" else set()


def _export(farm: FarmRun, out: Path, **kw) -> object:
    source = kw.pop("source", None) or ComputedSource(GroundTruthInputs())
    return export(farm.root, out, source, **kw)


@pytest.fixture(scope="module")
def exported(farm_run: FarmRun, tmp_path_factory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("export") / "BlanketGen-3DPW"
    return out, _export(farm_run, out)


def _pair_videos(farm: FarmRun) -> list[str]:
    return [k for k in farm.videos if PAIR in k]


def _load(out: Path, split: str = "test") -> dict:
    return json.loads(annotation_file(out, split).read_text())


# --- HybrIK's loader contract --------------------------------------------------------


def test_json_loads_with_pycocotools_and_has_hybrik_shapes(farm_run, exported) -> None:
    out, report = exported
    path = out / "json" / "3DPW_test_new.json"
    db = COCO(str(path))
    assert len(db.anns) > 0 and len(db.imgs) > 0
    n_frames = sum(len(read_manifest(farm_run.videos[k]).frames) for k in _pair_videos(farm_run))
    assert len(db.imgs) == n_frames
    for aid, ann in db.anns.items():
        img = db.loadImgs(ann["image_id"])[0]
        # What HybrIK's PW3D._lazy_load_json reads, with its reshapes.
        abs_path = out / "imageFiles" / img["sequence"] / img["file_name"]
        im = cv2.imread(str(abs_path))
        assert im is not None, abs_path
        assert (im.shape[1], im.shape[0]) == (img["width"], img["height"])
        assert np.array(ann["smpl_param"]["shape"]).reshape(10).shape == (10,)
        assert np.array(ann["smpl_param"]["pose"]).reshape(24, 3).shape == (24, 3)
        assert len(ann["smpl_param"]["trans"]) == 3
        assert ann["smpl_param"]["gender"] in ("male", "female")
        x, y, w, h = ann["bbox"]
        assert x >= 0 and y >= 0 and x + w <= img["width"] and y + h <= img["height"]
        assert w > 5 and h > 5
        assert len(img["cam_param"]["focal"]) == 2 and len(img["cam_param"]["princpt"]) == 2
        assert np.array(ann["h36m_joints"], dtype=np.float32).reshape(17, 3).shape == (17, 3)
        assert np.array(ann["smpl_joint_cam"]).size == 24 * 3
        assert np.array(ann["smpl_joint_img"], dtype=np.float32).reshape(24, 3).shape == (24, 3)
        assert np.array(ann["fitted_3d_pose"]).reshape(-1, 3).shape == (24, 3)
        assert np.array(ann["joint_2d"]).shape == (18, 3)
        assert np.array(ann["smpl_joint_occluded"]).shape == (24,)
        assert np.array(ann["h36m_joint_occluded"]).shape == (17,)
        assert 0.0 <= ann["blanket_coverage"] <= 1.0
        area = ann["silhouette_area"]
        assert (area is None and ann["blanket_coverage"] == 0.0) or area > 0
        assert aid == ann["id"]


def test_image_coordinates_are_the_projected_camera_coordinates(exported) -> None:
    out, _ = exported
    doc = _load(out)
    imgs = {i["id"]: i for i in doc["images"]}
    for ann in doc["annotations"]:
        cam = imgs[ann["image_id"]]["cam_param"]
        f, c = np.array(cam["focal"]), np.array(cam["princpt"])
        xyz = np.array(ann["smpl_joint_cam"]).reshape(24, 3)
        uvd = np.array(ann["smpl_joint_img"])
        np.testing.assert_allclose(uvd[:, 0], xyz[:, 0] / xyz[:, 2] * f[0] + c[0], atol=1e-3)
        np.testing.assert_allclose(uvd[:, 1], xyz[:, 1] / xyz[:, 2] * f[1] + c[1], atol=1e-3)
        np.testing.assert_allclose(uvd[:, 2], xyz[:, 2], atol=1e-5)


def test_camera_frame_smpl_reproduces_the_ground_truth(farm_run, exported) -> None:
    """smplx(pose_cam, shape, trans_cam) gives smpl_joint_cam, which is R X + t of the
    sequence file's own jointPositions; h36m_joints are the regressor on that mesh."""
    out, _ = exported
    sample = farm_run.sample
    doc = _load(out)
    imgs = {i["id"]: i for i in doc["images"]}
    seq = load_sequence(sequence_path(sample.dataset_root, "test", PAIR))
    reg = np.load(sample.smpl_dir / "J_regressor_h36m.npy")
    models = {g: BodyModel.from_dir(sample.smpl_dir, g) for g in ("male", "female")}
    for ann in doc["annotations"]:
        frame = imgs[ann["image_id"]]["frame_idx"]
        subj = seq.subjects[ann["person_id"]]
        world = subj.joint_positions[frame].reshape(24, 3)
        truth = world @ seq.cam_R[frame].T + seq.cam_t[frame]
        joints = np.array(ann["smpl_joint_cam"])
        np.testing.assert_allclose(joints, truth, atol=2e-5)
        p = ann["smpl_param"]
        body = models[p["gender"]].forward(
            np.array([p["pose"]]), np.array(p["shape"]), np.array([p["trans"]])
        )
        np.testing.assert_allclose(body.joints[0], truth, atol=1e-4)
        np.testing.assert_allclose(reg @ body.vertices[0], ann["h36m_joints"], atol=1e-4)


def test_occluded_subject_and_the_other_are_marked(farm_run, exported) -> None:
    out, _ = exported
    doc = _load(out)
    by_image: dict[int, list[dict]] = {}
    for a in doc["annotations"]:
        by_image.setdefault(a["image_id"], []).append(a)
    for img in doc["images"]:
        subject = read_manifest(farm_run.videos[f"test/{img['video']}"]).subject
        anns = by_image[img["id"]]
        assert sorted(a["person_id"] for a in anns) == [0, 1]  # both people of the pair
        for a in anns:
            assert a["occluded"] is (a["person_id"] == subject)
            assert a["blanket_video"] == img["video"]
            assert a["image_id"] == img["id"]
        assert img["file_name"] == f"{img['video']}/image_{img['frame_idx']:05d}.jpg"
        # frame k was composited on 3DPW's image k (not on image img_frame_ids[k])
        assert img["source_file_name"] == f"image_{img['frame_idx']:05d}.jpg"


def test_occlusion_labels_follow_the_blanket_mask(exported) -> None:
    out, _ = exported
    doc = _load(out)
    imgs = {i["id"]: i for i in doc["images"]}
    hidden = 0
    for ann in doc["annotations"]:
        img = imgs[ann["image_id"]]
        mask_path = (
            out / "test" / img["sequence"] / img["video"] / "masks" / img["source_file_name"]
        )
        alpha = cv2.imread(str(mask_path.with_suffix(".png")), cv2.IMREAD_GRAYSCALE) / 255.0
        uv = np.array(ann["smpl_joint_img"])[:, :2]
        for j, (u, v) in enumerate(uv):
            col, row = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
            inside = 0 <= col < alpha.shape[1] and 0 <= row < alpha.shape[0]
            assert ann["smpl_joint_in_image"][j] == int(inside)
            expected = inside and alpha[row, col] > 0.5
            assert ann["smpl_joint_occluded"][j] == int(expected), (ann["id"], j)
            hidden += int(expected)
        if ann["occluded"]:
            assert ann["blanket_coverage"] > 0.0
    assert hidden > 0  # the blanket does hide joints in this run


def test_blanket_coverage_matches_a_full_rasterization(farm_run, exported) -> None:
    """Coverage from front-facing triangles equals drawing every triangle."""
    out, _ = exported
    sample = farm_run.sample
    doc = _load(out)
    imgs = {i["id"]: i for i in doc["images"]}
    seq = load_sequence(sequence_path(sample.dataset_root, "test", PAIR))
    for ann in doc["annotations"][:4]:
        img = imgs[ann["image_id"]]
        frame = img["frame_idx"]
        subj = seq.subjects[ann["person_id"]]
        model = BodyModel.from_dir(sample.smpl_dir, subj.gender)
        body = model.forward(subj.poses[[frame]], subj.betas, subj.trans[[frame]])
        cam = body.vertices[0].astype(np.float64) @ seq.cam_R[frame].T + seq.cam_t[frame]
        uv = cam[:, :2] / cam[:, 2:] * seq.K[[0, 1], [0, 1]] + seq.K[:2, 2]
        full = np.zeros((seq.height, seq.width), np.uint8)
        for tri in np.round(uv[model.faces] * 16).astype(np.int32):
            cv2.fillConvexPoly(full, tri, 1, shift=4)
        front = rasterize_silhouette(uv, model.faces, full.shape)
        assert abs(int(front.sum()) - int(full.sum())) <= 0.01 * full.sum()
        mask = out / "test" / img["sequence"] / img["video"] / "masks" / img["source_file_name"]
        blanket = cv2.imread(str(mask.with_suffix(".png")), cv2.IMREAD_GRAYSCALE) > 127.5
        expected = (full.astype(bool) & blanket).sum() / full.sum()
        assert ann["blanket_coverage"] == pytest.approx(expected, abs=0.01)


# --- layout and statistics -------------------------------------------------------------


def test_paper_layout_with_hard_links_and_hybrik_image_root(farm_run, exported) -> None:
    out, report = exported
    for src in farm_run.videos.values():
        m = read_manifest(src)
        dst = out / m.split / m.sequence / m.video
        if not m.frames:
            assert not dst.exists()
            continue
        for f in m.frames:
            a, b = src / f.image, dst / f"image_{f.frame:05d}.jpg"
            assert b.is_file() and os.stat(a).st_ino == os.stat(b).st_ino
            assert (dst / f.mask).is_file()
        assert not (dst / "meta.json").exists()
    link = out / "imageFiles" / PAIR
    assert link.is_symlink() and link.resolve() == (out / "test" / PAIR).resolve()


def test_statistics_count_generated_skipped_and_exported(farm_run, exported) -> None:
    out, report = exported
    stats = json.loads((out / "stats.json").read_text())
    frames = {k: len(read_manifest(v).frames) for k, v in farm_run.videos.items()}
    test = stats["splits"]["test"]
    assert test["generated"] == {
        "videos": 2,
        "frames": sum(frames[k] for k in _pair_videos(farm_run)),
    }
    assert test["exported"] == test["generated"]
    assert test["annotations"] == 2 * test["exported"]["frames"]
    assert test["occluded_annotations"] == test["exported"]["frames"]
    assert stats["total"]["generated"]["videos"] == 3


def test_too_short_videos_are_skipped(farm_run, tmp_path) -> None:
    report = _export(farm_run, tmp_path / "e", options=ExportOptions(min_frames=3))
    solo = next(k for k in farm_run.videos if SOLO in k)
    skipped = {s.key: s for s in report.skipped}
    assert skipped[solo].category == "too_short"
    assert not (tmp_path / "e" / "json" / "3DPW_train_new.json").exists()
    st = report.stats.splits["train"]
    assert st.exported.videos == 0 and st.skipped["too_short"].videos == 1


# --- exclusions and incremental re-export ----------------------------------------------


def test_excluded_videos_leave_export_and_counts_then_come_back(farm_run, tmp_path) -> None:
    out = tmp_path / "inc"
    first = _export(farm_run, out)
    assert len(first.written) == 3
    json_path = annotation_file(out, "test")
    before = {a["id"]: a for a in _load(out)["annotations"]}
    mtime = json_path.stat().st_mtime_ns

    again = _export(farm_run, out)
    assert again.written == [] and again.unchanged == 3 and again.splits_written == []
    assert json_path.stat().st_mtime_ns == mtime

    gone = _pair_videos(farm_run)[0]
    excl = tmp_path / "exclusions.json"
    write_exclusions(
        excl,
        {
            gone: Verdict("excluded", "simulation", "blanket through the knee"),
            "test/courtyard_pair_00_s0_f00030": Verdict("failed", "render"),
        },
    )
    report = _export(farm_run, out, exclusions=JsonExclusions(excl))
    assert report.removed == [gone] and report.written == [] and report.splits_written == ["test"]
    video = gone.split("/", 1)[1]
    assert not (out / "test" / PAIR / video).exists()
    doc = _load(out)
    assert all(i["video"] != video for i in doc["images"])
    assert all(a["blanket_video"] != video for a in doc["annotations"])
    n_gone = len(read_manifest(farm_run.videos[gone]).frames)
    stats = json.loads((out / "stats.json").read_text())["splits"]["test"]
    assert stats["exported"]["videos"] == 1
    assert stats["excluded"] == {"videos": 1, "frames": n_gone}
    assert stats["excluded_by_reason"] == {"simulation": {"videos": 1, "frames": n_gone}}
    assert stats["generated"]["videos"] == 2  # still generated, no longer exported
    assert stats["failed_jobs_without_video"] == 1
    # The unchanged video kept its ids.
    for a in doc["annotations"]:
        assert before[a["id"]]["smpl_joint_cam"] == a["smpl_joint_cam"]

    back = _export(farm_run, out)
    assert back.written == [gone]
    assert {a["id"] for a in _load(out)["annotations"]} == set(before)


def test_damaged_records_cache_rebuilds_that_video(farm_run, tmp_path) -> None:
    out = tmp_path / "export"
    _export(farm_run, out)
    before = _split_bytes(out)
    cache = sorted((out / ".export" / "records").rglob("*.records"))
    cache[0].write_bytes(cache[0].read_bytes()[:-100])  # cut short
    cache[1].unlink()
    report = _export(farm_run, out)
    assert len(report.written) == 2 and report.unchanged == len(cache) - 2
    assert _split_bytes(out) == before


def test_changed_manifest_rebuilds_only_that_video(farm_run, tmp_path) -> None:
    farm = tmp_path / "farm"
    shutil.copytree(farm_run.root, farm, symlinks=True, ignore=_farm_scratch)
    copy = FarmRun(farm, farm_run.sample, farm_run.run, farm_run.jobs, {})
    out = tmp_path / "out"
    _export(copy, out)
    meta = next(farm.glob(f"test/{PAIR}/*/meta.json"))
    doc = json.loads(meta.read_text())
    doc["created_at"] = "2000-01-01T00:00:00+00:00"
    meta.write_text(json.dumps(doc, indent=2))
    report = _export(copy, out)
    assert report.written == [f"test/{meta.parent.name}"] and report.unchanged == 2


def test_a_ground_truth_suspect_is_counted_kept_and_left_out_on_request(
    farm_run, tmp_path, monkeypatch
) -> None:
    """A real video whose manifest carries a suspect verdict (the ground-truth check):
    counted in stats.json, exported by default, left out with ``exclude_suspects`` and
    back without it (tests/test_export_suspects.py covers the command and the index)."""
    from farm.labels import gt_check
    from farm.labels.gt_check import FRAME_THRESHOLD, check_video

    farm = tmp_path / "farm"
    shutil.copytree(farm_run.root, farm, symlinks=True, ignore=_farm_scratch)
    copy = FarmRun(farm, farm_run.sample, farm_run.run, farm_run.jobs, {})
    meta = next(farm.glob(f"test/{PAIR}/*/meta.json"))
    key = f"test/{meta.parent.name}"
    doc = json.loads(meta.read_text())
    frames = doc["result"]["frames_written"]
    monkeypatch.setattr(gt_check, "MIN_EVIDENCE_FRAMES", len(frames))  # a short video
    check = check_video(frames, np.full(len(frames), 3 * FRAME_THRESHOLD))
    assert check.suspect, check
    doc["result"]["ground_truth"] = check.model_dump(mode="json")
    meta.write_text(json.dumps(doc, indent=2))
    flagged = {"videos": 1, "frames": len(frames)}

    out = tmp_path / "out"
    kept = _export(copy, out)
    assert key in kept.written and len(kept.written) == 3
    test = json.loads((out / "stats.json").read_text())["splits"]["test"]
    assert test["gt_suspect"] == test["gt_suspect_exported"] == flagged

    left = _export(copy, out, options=ExportOptions(exclude_suspects=True))
    assert left.removed == [key] and left.written == []
    (skip,) = [s for s in left.skipped if s.key == key]
    assert (skip.category, skip.reason) == ("gt_suspect", f"gt_suspect: {check.reason}")
    assert all(i["video"] != meta.parent.name for i in _load(out)["images"])
    test = json.loads((out / "stats.json").read_text())["splits"]["test"]
    assert test["gt_suspect"] == flagged and test["gt_suspect_exported"]["videos"] == 0

    back = _export(copy, out)
    assert back.written == [key] and back.unchanged == 2
    assert any(i["video"] == meta.parent.name for i in _load(out)["images"])


def test_ledger_exclusions(farm_run, tmp_path) -> None:
    from farm.scheduler.ledger import Ledger
    from farm.settings import FarmSettings

    srv = start_redis(tmp_path / "redis")
    try:
        client = srv.client()
        ledger = Ledger(client, FarmSettings())
        ledger.create_run(farm_run.run)
        ledger.add_jobs(farm_run.jobs)
        target = farm_run.jobs[1]
        ledger.exclude(target.job_id, "ground_truth", note="body drifts", who="test")
        source = LedgerExclusions(ledger, farm_run.run.name)
        verdicts = source.verdicts()
        key = f"{target.spec.split}/{target.spec.video_name}"
        assert verdicts == {key: Verdict("excluded", "ground_truth", "body drifts")}
        report = _export(farm_run, tmp_path / "e", exclusions=source)
        assert key in {s.key for s in report.skipped if s.category == "excluded"}
        assert report.stats.splits["test"].excluded_by_reason["ground_truth"].videos == 1
        client.close()
    finally:
        srv.close()


# --- annotations from the user's HybrIK JSON -------------------------------------------


def _user_json(exported_doc: dict, path: Path) -> None:
    """A 3DPW-style HybrIK file for the source frames: no person_id (matched by pose),
    plus a field of the user's own that the export must keep."""
    images, anns, seen = [], [], set()
    for img in exported_doc["images"]:
        if img["frame_idx"] in seen:
            continue
        seen.add(img["frame_idx"])
        images.append(
            {
                "id": 7000 + img["frame_idx"],
                "file_name": img["source_file_name"],
                "sequence": img["sequence"],
                "width": img["width"],
                "height": img["height"],
                "cam_param": img["cam_param"],
            }
        )
        for a in exported_doc["annotations"]:
            if a["image_id"] == img["id"]:
                keep = {
                    k: a[k]
                    for k in (
                        "bbox",
                        "smpl_param",
                        "h36m_joints",
                        "smpl_joint_cam",
                        "smpl_joint_img",
                    )
                }
                anns.append(
                    {
                        **keep,
                        "id": 900 + len(anns),
                        "image_id": 7000 + img["frame_idx"],
                        "mine": a["person_id"],
                    }
                )
    path.write_text(json.dumps({"images": images, "annotations": anns}))


def test_annotations_from_the_users_hybrik_json(farm_run, exported, tmp_path) -> None:
    out, _ = exported
    computed = _load(out)
    user = tmp_path / "3DPW_test_new.json"
    _user_json(computed, user)
    out2 = tmp_path / "derived"
    _export(farm_run, out2, source=HybrikJsonSource([user], GroundTruthInputs()))
    doc = _load(out2)
    COCO(str(annotation_file(out2, "test")))
    assert len(doc["images"]) == len(computed["images"])
    assert len(doc["annotations"]) == len(computed["annotations"])
    by_id = {a["id"]: a for a in computed["annotations"]}
    for a in doc["annotations"]:
        assert a["person_id"] == a["mine"]  # matched by pose without person_id
        ref = by_id[a["id"]]  # same stable ids as the computed export
        assert a["occluded"] == ref["occluded"]
        assert a["smpl_joint_occluded"] == ref["smpl_joint_occluded"]
        assert a["blanket_coverage"] == pytest.approx(ref["blanket_coverage"])
        assert a["smpl_param"] == ref["smpl_param"]


def test_user_json_errors_name_the_field(farm_run, tmp_path) -> None:
    user = tmp_path / "bad.json"
    user.write_text(
        json.dumps({"images": [{"id": 1, "file_name": "image_00000.jpg"}], "annotations": []})
    )
    with pytest.raises(DataError) as err:
        HybrikJsonSource([user], GroundTruthInputs())._load()
    assert err.value.file == str(user) and err.value.key == "images[0].sequence"


def test_user_json_values_pass_through_and_layout_does_not_matter(
    farm_run, exported, tmp_path
) -> None:
    """The user's values are written as the file spells them (unparsed), compacted: an
    indented file and a compact one give the same bytes; unknown fields survive."""
    user = tmp_path / "3DPW_test_new.json"
    _user_json(_load(exported[0]), user)
    doc = json.loads(user.read_text())
    for a in doc["annotations"]:
        a["extra_field"] = {"note": "kept as is", "score": 0.5}
    outs = {}
    for name, text in (("indented", json.dumps(doc, indent=2)),
                       ("compact", json.dumps(doc, separators=(",", ":")))):  # fmt: skip
        path = tmp_path / f"{name}.json"
        path.write_text(text)
        outs[name] = tmp_path / f"out_{name}"
        _export(farm_run, outs[name], source=HybrikJsonSource([path], GroundTruthInputs()))
    assert _split_bytes(outs["indented"]) == _split_bytes(outs["compact"])
    raw = annotation_file(outs["indented"], "test").read_bytes()
    assert b"\n" not in raw and b'"extra_field":{"note":"kept as is","score":0.5}' in raw


def test_user_json_structure_errors_name_the_place(tmp_path) -> None:
    cases = {
        "no_images.json": ({"annotations": []}, "images"),
        "ann_not_object.json": (
            {"images": [], "annotations": [{"image_id": 1}, 5]},
            "annotations[1]",
        ),
        "bad_image_id.json": (
            {
                "images": [
                    {
                        "id": 1,
                        "file_name": "a.jpg",
                        "sequence": "s",
                        "width": 2,
                        "height": 2,
                        "cam_param": {},
                    }
                ],
                "annotations": [{"image_id": 2}],
            },
            "annotations[0].image_id",
        ),  # fmt: skip
    }
    for name, (doc, key) in cases.items():
        path = tmp_path / name
        path.write_text(json.dumps(doc))
        with pytest.raises(DataError) as err:
            HybrikJsonSource([path], GroundTruthInputs())._load()
        assert err.value.file == str(path) and err.value.key == key, (name, str(err.value))
    (tmp_path / "broken.json").write_text('{"images": [')
    with pytest.raises(DataError, match="valid JSON"):
        HybrikJsonSource([tmp_path / "broken.json"], GroundTruthInputs())._load()


# --- evaluation on the export ---------------------------------------------------------


def test_farm_eval_prints_the_paper_table(exported, tmp_path) -> None:
    out, _ = exported
    gt = load_ground_truth(out, "test")
    rng = np.random.default_rng(0)
    doc = _load(out)
    h36m = {a["id"]: np.array(a["h36m_joints"]) for a in doc["annotations"]}
    exact = tmp_path / "exact.json"
    write_predictions(
        exact,
        gt.ids,
        h36m17=np.stack([h36m[i] for i in gt.ids]) * 1.3 + 2.0,
        smpl24=gt.smpl24,
        name="exact",
    )
    noisy_smpl = gt.smpl24 + rng.normal(scale=0.03, size=gt.smpl24.shape)
    noisy = tmp_path / "noisy.json"
    write_predictions(noisy, gt.ids, smpl24=noisy_smpl, name="noisy-model")
    scores = tmp_path / "scores.json"
    result = CliRunner().invoke(
        app, ["eval", str(exact), str(noisy), "--gt", str(out), "--json-out", str(scores)]
    )
    assert result.exit_code == 0, result.output
    assert "BlanketGen-3DPW" in result.output and "noisy-model" in result.output
    data = json.loads(scores.read_text())
    ex, no = data["models"]
    assert ex["sets"]["lsp14"]["occluded_mm"] < 1e-3 and ex["sets"]["smpl24"]["all_mm"] < 1e-3
    want = pa_mpjpe_mm(noisy_smpl[gt.occluded], gt.smpl24[gt.occluded])
    assert no["sets"]["smpl24"]["occluded_mm"] == pytest.approx(want, abs=0.01)

    missing = tmp_path / "missing.json"
    write_predictions(missing, gt.ids[1:], smpl24=gt.smpl24[1:])
    bad = CliRunner().invoke(app, ["eval", str(missing), "--gt", str(out)])
    assert bad.exit_code == 2
    assert str(missing) in bad.output and str(gt.ids[0]) in bad.output


def test_farm_export_command_with_exclusions_file(farm_run, tmp_path) -> None:
    excl = tmp_path / "x.json"
    gone = _pair_videos(farm_run)[1]
    write_exclusions(excl, {gone: Verdict("excluded", "ground_truth")})
    out = tmp_path / "cli"
    result = CliRunner().invoke(
        app,
        [
            "export",
            "--farm-out",
            str(farm_run.root),
            "--out",
            str(out),
            "--exclusions",
            str(excl),
            "--min-frames",
            "3",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "ground_truth" in result.output and "too_short" in result.output
    stats = json.loads((out / "stats.json").read_text())
    assert stats["total"]["exported"]["videos"] == 1
    bad = CliRunner().invoke(
        app, ["export", "--farm-out", str(farm_run.root), "--out", str(farm_run.root)]
    )
    assert bad.exit_code == 2 and "--out must differ" in bad.output


# --- labels computed when the video was made (farm.labels.labels_file) ----------------------------


def _split_bytes(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((out / "json").glob("*.json"))}


def test_labels_file_is_promoted_and_checksummed_for_every_subject(farm_run) -> None:
    for key, folder in farm_run.videos.items():
        manifest = read_manifest(folder)
        assert LABELS_FILE in manifest.checksums, key
        labels = read_labels(folder)
        assert labels is not None and labels.frames == tuple(f.frame for f in manifest.frames)
        assert labels.source_frames == labels.frames  # frame k is 3DPW's image k
        n_subjects = 2 if PAIR in key else 1
        assert sorted(s.person for s in labels.subjects) == list(range(n_subjects))
        for s in labels.subjects:
            assert s.labelled.all() and s.smpl_pixel.shape == (len(labels.frames), 24)
    assert verify_checksums(next(iter(farm_run.videos.values()))) == []


def test_export_from_label_files_equals_the_mask_computation(farm_run, exported, tmp_path) -> None:
    """Both modes: the JSON made from labels.npz is byte-identical to the old path's."""
    out, _ = exported
    old = tmp_path / "from_masks"
    _export(farm_run, old, source=ComputedSource(GroundTruthInputs(), use_label_files=False))
    assert _split_bytes(old) == _split_bytes(out)
    assert any(a["blanket_coverage"] for a in _load(out)["annotations"])
    user = tmp_path / "3DPW_test_new.json"
    _user_json(_load(out), user)
    derived = {}
    for use in (True, False):
        dest = tmp_path / f"derived_{use}"
        _export(
            farm_run,
            dest,
            source=HybrikJsonSource([user], GroundTruthInputs(), use_label_files=use),
        )
        derived[use] = _split_bytes(dest)
    assert derived[True] == derived[False] and derived[True]


def test_parallel_export_equals_serial_and_hands_smplx_back(farm_run, exported, tmp_path) -> None:
    """Worker processes build the same bytes. A video without labels.npz needs smplx,
    which a forked worker may not run: it is handed back and built in the parent (one
    such video) or in spawned processes (several)."""
    out, _ = exported
    farm = tmp_path / "farm"
    shutil.copytree(farm_run.root, farm, symlinks=True, ignore=_farm_scratch)
    labels = sorted(farm.glob(f"*/*/*/{LABELS_FILE}"))
    labels[0].unlink()
    copy = FarmRun(farm, farm_run.sample, farm_run.run, farm_run.jobs, {})
    report = _export(copy, tmp_path / "parallel", options=ExportOptions(jobs=2))
    assert _split_bytes(tmp_path / "parallel") == _split_bytes(out)
    assert report.label_sources == {"videos from labels.npz": 2, "videos computed": 1}
    key = f"{labels[0].parents[2].name}/{labels[0].parent.name}"
    assert report.handed_back == [key]
    assert len(report.written) == 3 and not report.skipped
    labels[1].unlink()
    report = _export(copy, tmp_path / "spawned", options=ExportOptions(jobs=2))
    assert _split_bytes(tmp_path / "spawned") == _split_bytes(out)
    assert report.label_sources == {"videos from labels.npz": 1, "videos computed": 2}
    assert len(report.handed_back) == 2 and not report.skipped
    user = tmp_path / "3DPW_test_new.json"
    _user_json(_load(out), user)
    derived = {}
    for jobs in (1, 2):
        dest = tmp_path / f"derived_{jobs}"
        source = HybrikJsonSource([user], GroundTruthInputs())
        _export(copy, dest, source=source, options=ExportOptions(jobs=jobs))
        derived[jobs] = _split_bytes(dest)
    assert derived[1] == derived[2]


def test_export_with_label_files_decodes_no_mask_and_falls_back_without(
    farm_run, exported, tmp_path
) -> None:
    """Blank every mask: the labels still come from labels.npz, so the export is
    unchanged; remove labels.npz (a video the worker could not label) and they come
    from the blank masks."""
    out, _ = exported
    farm = tmp_path / "farm"
    shutil.copytree(farm_run.root, farm, symlinks=True, ignore=_farm_scratch)
    masks = list(farm.glob("*/*/*/masks/*.png"))
    assert masks
    for m in masks:
        shape = cv2.imread(str(m), cv2.IMREAD_UNCHANGED).shape
        cv2.imwrite(str(m), np.zeros(shape, np.uint8))
    copy = FarmRun(farm, farm_run.sample, farm_run.run, farm_run.jobs, {})
    _export(copy, tmp_path / "with_labels")
    assert _split_bytes(tmp_path / "with_labels") == _split_bytes(out)
    for f in farm.glob(f"*/*/*/{LABELS_FILE}"):
        f.unlink()
    _export(copy, tmp_path / "without")
    anns = _load(tmp_path / "without")["annotations"]
    assert anns and not any(any(a["smpl_joint_occluded"]) for a in anns)
    assert all(a["blanket_coverage"] == 0.0 for a in anns)


def test_bad_labels_file_names_the_field(farm_run, tmp_path) -> None:
    folder = tmp_path / "v"
    shutil.copytree(next(iter(farm_run.videos.values())), folder)
    with np.load(folder / LABELS_FILE, allow_pickle=False) as npz:
        good = {k: npz[k] for k in npz.files}
    assert read_labels(folder) is not None

    def broken(**arrays) -> None:
        np.savez(folder / LABELS_FILE, **{**good, **arrays})

    broken(subjects=good["subjects"][:, :-1])
    with pytest.raises(
        DataError, match=r"labels\.npz.*'subjects'.*shape \(2, 3, 343\).*got \(2, 2, 343\)"
    ):
        read_labels(folder)
    broken(subjects=np.array([{"code": "no"}], dtype=object))
    with pytest.raises(DataError, match=r"'subjects'.*numeric"):
        read_labels(folder)  # an object array would need pickle: refused
    header = json.loads(good["header"].tobytes())
    header["columns"] = header["columns"][1:]
    broken(header=np.frombuffer(json.dumps(header).encode(), dtype=np.uint8))
    with pytest.raises(DataError, match=r"header\.columns"):
        read_labels(folder)
    (folder / LABELS_FILE).write_bytes(b"not a zip")
    with pytest.raises(DataError, match=r"labels\.npz.*\.npz"):
        read_labels(folder)
