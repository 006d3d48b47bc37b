"""Ground-truth errors flagged automatically: the 2D check, the labels'
``gt_error`` column, the worker's verdict in ``meta.json``, the ledger's ``gt_suspect``
and ``farm status``.

The check (:mod:`farm.labels.gt_check`) is tested on constructed arrays with known
answers; ``gt_error`` on the sample's real sequences (smplx, blank masks: no Blender);
the worker's verdict on real Blender jobs, one on the intact sample and one whose 3DPW
detections were moved off the body over a stretch of frames; the ledger and
``farm status --json`` against a real redis-server, fed with the fields the worker
builds from a result (:func:`farm.worker.finish.result_fields`).
"""

from __future__ import annotations

import dataclasses
import json
import uuid
from pathlib import Path

import cv2
import numpy as np
import orjson
import pytest
from farm_testing import copy_dataset_root, raw_sequence, tiny_run
from typer.testing import CliRunner

from farm.contract import GroundTruthCheck, JobResult, StopReason
from farm.labels import gt_check
from farm.labels.gt_check import OPENPOSE_TO_SMPL, check_video, frame_errors

PAIR = "courtyard_pair_00"
SOLO = "outdoors_solo_00"
OP = [op for op, _ in OPENPOSE_TO_SMPL]
SMPL = [sm for _, sm in OPENPOSE_TO_SMPL]


# --- the check on constructed arrays ----------------------------------------------------------


def _frames(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` frames of projected joints, detections exactly on them (confidence 0.9)
    and a 100 x 200 px box (size 200)."""
    uv = rng.uniform(50, 150, (n, 24, 2))
    det = np.zeros((n, 18, 3))
    det[:, OP, :2] = uv[:, SMPL]
    det[:, OP, 2] = 0.9
    det[:, [0, 14, 15, 16, 17]] = [500.0, 500.0, 1.0]  # face keypoints: SMPL has none
    box = np.tile([10.0, 20.0, 100.0, 200.0], (n, 1))
    return det, uv, box


def test_frame_error_is_the_median_matched_distance_over_the_box_size() -> None:
    rng = np.random.default_rng(0)
    det, uv, box = _frames(3, rng)
    # Frame 0: every matched detection 10 px right: 10 / 200.
    det[0, OP, 0] += 10.0
    # Frame 1: distances 0, 1, ..., 12 px along a random direction: median 6 px.
    ang = rng.uniform(0, 2 * np.pi, 13)
    dist = np.arange(13.0)
    det[1, OP, 0] += dist * np.cos(ang)
    det[1, OP, 1] += dist * np.sin(ang)
    # Frame 2: one wild detection (a swapped wrist) does not decide the median.
    det[2, OP[3], :2] += 300.0
    err = frame_errors(det, uv, box)
    np.testing.assert_allclose(err, [10 / 200, 6 / 200, 0.0], atol=1e-12)
    # The box's longer side is the person's size, whichever it is.
    wide = box.copy()
    wide[:, 2:] = [400.0, 100.0]
    np.testing.assert_allclose(frame_errors(det, uv, wide), [10 / 400, 6 / 400, 0.0], atol=1e-12)


def test_missing_detections_are_no_evidence() -> None:
    """Zeros (3DPW's failed detection), low confidence, too few joints, no box, or
    joints that were not projected: NaN, never a large error."""
    rng = np.random.default_rng(1)
    det, uv, box = _frames(6, rng)
    det[:, OP, 0] += 100.0  # every frame would be far off, were it evidence
    det[0] = 0.0  # the detector failed
    det[1, OP, 2] = gt_check.MIN_CONFIDENCE - 0.01  # detections it does not trust
    keep = gt_check.MIN_JOINTS - 1
    det[2, OP[keep:], :] = 0.0  # too few confident matched keypoints
    det[3, OP[gt_check.MIN_JOINTS :], :] = 0.0  # exactly MIN_JOINTS: evidence
    box[4] = np.nan  # the body is not in the image
    uv[5] = np.nan  # the body was not labelled in this frame
    err = frame_errors(det, uv, box)
    assert np.isnan(err[[0, 1, 2, 4, 5]]).all()
    assert err[3] == pytest.approx(100.0 / 200.0)


def test_check_video_counts_missing_frames_apart_and_orders_the_worst() -> None:
    frames = list(range(100, 120))
    err = np.full(20, 0.02)
    err[[3, 4, 5, 6, 7]] = np.nan  # missing: neither good nor bad
    err[[10, 12, 15, 16]] = [0.5, 0.3, 0.9, 0.4]  # 4 of 15 evidence frames over 0.1
    c = check_video(frames, err)
    assert isinstance(c, GroundTruthCheck)
    assert (c.evidence_frames, c.missing_frames, c.over_frames) == (15, 5, 4)
    assert c.over_share == pytest.approx(4 / 15) and c.suspect
    assert c.worst_frames == [115, 110, 116] and c.worst_errors == [0.9, 0.5, 0.4]
    assert c.median_error == pytest.approx(0.02)
    assert "4 of 15 frames" in c.reason and "frame 115" in c.reason
    # The same mismatches among many more good frames are under the share: not suspect.
    many = np.concatenate([err, np.full(10, 0.02)])
    calm = check_video(list(range(30)), many)
    assert calm.over_frames == 4 and calm.over_share == pytest.approx(4 / 25)
    assert not calm.suspect and calm.reason == ""


def test_too_little_evidence_is_never_flagged() -> None:
    n_ev = gt_check.MIN_EVIDENCE_FRAMES - 1
    err = np.full(30, np.nan)
    err[:n_ev] = 1.0  # every frame with evidence is far off, but there are too few
    c = check_video(list(range(30)), err)
    assert c.evidence_frames == n_ev and c.missing_frames == 30 - n_ev
    assert c.over_frames == n_ev and not c.suspect
    err[n_ev] = 1.0  # one more evidence frame: now it is
    assert check_video(list(range(30)), err).suspect
    nothing = check_video(list(range(5)), np.full(5, np.nan))
    assert nothing.evidence_frames == 0 and nothing.median_error is None
    assert nothing.over_share is None and nothing.worst_frames == [] and not nothing.suspect
    # Fewer than MIN_OVER_FRAMES mismatches are not enough, whatever their share.
    few = np.full(5, 0.01)
    few[: gt_check.MIN_OVER_FRAMES - 1] = 1.0
    c = check_video(list(range(5)), few)
    assert c.over_share is not None and c.over_share >= gt_check.SUSPECT_SHARE
    assert not c.suspect


# --- gt_error in the labels, on the sample's sequences (no Blender) ---------------------------


def _in_front(uvd: np.ndarray) -> np.ndarray:
    """Projected joints (u, v) where they are in front of the camera, NaN behind it."""
    return np.where(uvd[..., 2:3] > 0, uvd[..., :2], np.nan)


def _blank_video(sample, folder: Path, name: str, frames: range, dataset_root: Path):
    """A staged video of ``frames`` with blank masks (labels need masks, not renders)."""
    from farm.storage.finished_videos import VideoFolder

    seq = sample.sequence(name)
    (folder / "masks").mkdir(parents=True)
    masks = []
    for f in frames:
        masks.append(f"masks/image_{f:05d}.png")
        cv2.imwrite(str(folder / masks[-1]), np.zeros((sample.height, sample.width), np.uint8))
    return VideoFolder(
        split=seq.split,
        sequence=name,
        video=f"{name}_s0_f{frames[0]:05d}",
        folder=str(folder),
        frames=tuple(frames),
        masks=tuple(masks),
        dataset_root=str(dataset_root),
        smpl_dir=str(sample.smpl_dir),
    )


@pytest.mark.parametrize("name", [PAIR, SOLO])
def test_intact_sample_has_small_gt_error_for_every_subject(sample_root, tmp_path, name) -> None:
    from farm.dataset.threedpw import load_sequence
    from farm.labels.camera import cam_to_pixels
    from farm.labels.compute import compute_video_labels
    from farm.labels.ground_truth import GroundTruthInputs

    n = load_sequence(sample_root.sequence(name).path).n_frames
    video = _blank_video(sample_root, tmp_path / "v", name, range(n), sample_root.dataset_root)
    labels = compute_video_labels(GroundTruthInputs(), video)
    assert labels.subjects
    for s in labels.subjects:
        assert s.gt_error.shape == (n,) and s.gt_error.dtype == np.float64
        ok = np.isfinite(s.gt_error)
        assert ok[s.labelled].mean() > 0.9 and not ok[~s.labelled].any()
        assert np.nanmax(s.gt_error) < gt_check.FRAME_THRESHOLD / 2
        # The same pixels as the labels: the joints projected with the file's camera.
        uv = cam_to_pixels(s.joints_cam, np.array(labels.focal), np.array(labels.princpt))
        again = np.where(s.labelled, frame_errors(s.joint_2d, _in_front(uv), s.bbox), np.nan)
        np.testing.assert_array_equal(again, s.gt_error)
        assert not check_video(labels.frames, s.gt_error).suspect


def test_displaced_ground_truth_stretch_is_flagged(sample_root, tmp_path) -> None:
    """Subject 0's world translation moved 0.5 m sideways over frames 10..21: those
    frames' errors jump, the video is suspect and its worst frames lie in the stretch;
    subject 1, untouched, is not."""
    from farm.labels.compute import compute_video_labels
    from farm.labels.ground_truth import GroundTruthInputs

    raw = raw_sequence(sample_root, PAIR)
    stretch = np.arange(10, 22)
    trans = np.array(raw["trans"][0], dtype=np.float64)
    trans[stretch, 0] += 0.5
    raw["trans"][0] = trans
    copy_dataset_root(sample_root, tmp_path, raw, PAIR)
    video = _blank_video(sample_root, tmp_path / "v", PAIR, range(40), tmp_path / "3DPW")
    labels = compute_video_labels(GroundTruthInputs(), video)
    s0, s1 = labels.subject(0), labels.subject(1)
    assert s0 is not None and s1 is not None
    inside = s0.gt_error[stretch]
    outside = np.delete(s0.gt_error, stretch)
    assert np.nanmin(inside) > gt_check.FRAME_THRESHOLD > np.nanmax(outside)
    c = check_video(labels.frames, s0.gt_error)
    assert c.suspect and c.over_frames == np.isfinite(inside).sum()
    assert set(c.worst_frames) <= set(stretch.tolist()) and c.reason
    assert not check_video(labels.frames, s1.gt_error).suspect


# --- the worker's verdict, on real Blender jobs -----------------------------------------------

JOB_FRAMES = 6
#: Detections moved this far (px, in a 180 x 320 image) over frames 1..4 of the second job.
SHIFT_PX = 60.0
SHIFTED = [1, 2, 3, 4]


def _job(sample_root, root: Path, dataset_root: Path):
    """One real Blender job over frames 0..5 of the pair's subject 0, promoted."""
    from farm.dataset.threedpw import load_sequence
    from farm.scheduler.plan import make_job
    from farm.storage.layout import promote, staging_dir
    from farm.worker.execute import execute_job

    run = tiny_run(
        root.name, dataset_root, sample_root.smpl_dir, root, frame_limit=JOB_FRAMES, grid=20
    )
    n = load_sequence(sample_root.sequence(PAIR).path).n_frames
    job = make_job(run, "test", PAIR, 0, 0, JOB_FRAMES, n)
    # The tiny cloth is not what this is about: do not let it count as fallen off, or
    # as covering too little.
    scene = job.spec.scene.model_copy(update={"falloff_threshold_m": 2.0, "min_coverage": 0.0})
    job = dataclasses.replace(job, spec=job.spec.model_copy(update={"scene": scene}))
    staging = staging_dir(root, job.spec.video_name, "t")
    result = execute_job(job.spec, staging)
    assert result.ok, result.message
    assert result.frames_written == list(range(JOB_FRAMES))
    assert promote(staging, job.output)
    return Path(job.output), result


@pytest.fixture(scope="module")
def intact_job(sample_root, tmp_path_factory):
    root = tmp_path_factory.mktemp("gt_intact")
    return _job(sample_root, root, sample_root.dataset_root)


@pytest.mark.blender
def test_job_labels_carry_gt_error_and_meta_json_the_verdict(intact_job) -> None:
    from farm.labels.camera import cam_to_pixels
    from farm.labels.labels_file import read_labels
    from farm.storage.layout import MANIFEST, read_manifest
    from farm.worker.finish import result_fields

    video, result = intact_job
    labels = read_labels(video)
    assert labels is not None and labels.frames == tuple(range(JOB_FRAMES))
    for s in labels.subjects:  # every subject, not only the video's own
        assert s.gt_error.shape == (JOB_FRAMES,)
        assert np.isfinite(s.gt_error[s.labelled]).all()
        uv = cam_to_pixels(s.joints_cam, np.array(labels.focal), np.array(labels.princpt))
        np.testing.assert_array_equal(
            s.gt_error,
            np.where(s.labelled, frame_errors(s.joint_2d, _in_front(uv), s.bbox), np.nan),
        )
    sub = labels.subject(0)
    assert sub is not None and sub.labelled.all()
    assert np.nanmax(sub.gt_error) < gt_check.FRAME_THRESHOLD
    gt = read_manifest(video).result.ground_truth
    assert gt is not None and gt == result.ground_truth
    assert gt == check_video(labels.frames, sub.gt_error)
    assert not gt.suspect and gt.reason == ""
    assert gt.evidence_frames == JOB_FRAMES and gt.missing_frames == 0
    assert set(gt.worst_frames) <= set(labels.frames)
    raw = json.loads((video / MANIFEST).read_text())
    assert raw["result"]["ground_truth"]["suspect"] is False
    assert result_fields(result, output=str(video), log_path=None)["gt_suspect"] is False


@pytest.mark.blender
def test_job_with_detections_off_the_body_is_suspect(sample_root, tmp_path) -> None:
    """The same job on a copy of the sequence whose subject-0 detections are moved
    SHIFT_PX right in frames 1..4: the render is the same (the detections are not
    rendered), the verdict in meta.json is suspect, with those frames the worst."""
    from farm.storage.layout import read_manifest
    from farm.worker.finish import result_fields

    raw = raw_sequence(sample_root, PAIR)
    p2d = np.array(raw["poses2d"][0], dtype=np.float64)  # (N, 3, 18): x, y, confidence
    detected = p2d[SHIFTED, 2, :] > 0
    p2d[SHIFTED, 0, :] += np.where(detected, SHIFT_PX, 0.0)
    raw["poses2d"][0] = p2d
    copy_dataset_root(sample_root, tmp_path, raw, PAIR)
    video, result = _job(sample_root, tmp_path / "gt_shifted", tmp_path / "3DPW")
    gt = read_manifest(video).result.ground_truth
    assert gt is not None and gt.suspect, gt
    assert gt.over_frames == len(SHIFTED) and gt.evidence_frames == JOB_FRAMES
    assert set(gt.worst_frames) <= set(SHIFTED) and "4 of 6 frames" in gt.reason
    assert result_fields(result, output=str(video), log_path=None)["gt_suspect"] is True


@pytest.mark.blender
def test_labels_file_of_another_version_is_refused(intact_job, tmp_path) -> None:
    """A labels.npz of another layout version (version 2 had no gt_error column) is
    refused by the export, naming the file, the field and the version expected."""
    import shutil

    from farm.errors import DataError
    from farm.labels.compute import reference_labels
    from farm.labels.ground_truth import GroundTruthInputs
    from farm.labels.labels_file import LABELS_FILE, read_labels
    from farm.storage.finished_videos import entry_from_manifest
    from farm.storage.layout import MANIFEST

    video, _ = intact_job
    copy = tmp_path / "test" / PAIR / video.name
    shutil.copytree(video, copy)
    assert read_labels(copy) is not None
    with np.load(copy / LABELS_FILE, allow_pickle=False) as npz:
        header = orjson.loads(npz["header"].tobytes())
        matrix = npz["subjects"]
    header["version"] = 2
    header["columns"] = [c for c in header["columns"] if c[0] != "gt_error"]
    np.savez(
        copy / LABELS_FILE,
        header=np.frombuffer(orjson.dumps(header), dtype=np.uint8),
        subjects=matrix[..., :-1],
    )
    expected = r"labels\.npz, key 'header\.version': expected labels version 3, got 2$"
    with pytest.raises(DataError, match=expected):
        read_labels(copy)
    entry = entry_from_manifest(copy / MANIFEST, "x")
    with pytest.raises(DataError, match=expected):
        reference_labels(GroundTruthInputs(), entry)


# --- the ledger and farm status ---------------------------------------------------------------


def _result(spec, errors: list[float]) -> JobResult:
    """The result a worker would complete with: the check of these frame errors."""
    frames = list(range(spec.start_frame, spec.start_frame + len(errors)))
    return JobResult(
        spec_digest=spec.digest(),
        video=spec.video_name,
        frames_written=frames,
        stop_reason=StopReason.END_OF_SEQUENCE,
        blanket_color=(0.5, 0.5, 0.5),
        ground_truth=check_video(frames, np.array(errors)),
    )


@pytest.mark.redis
def test_farm_status_counts_suspects(redis_server, tmp_path) -> None:
    """Completions built from real results (one suspect per sequence, one clean, one
    without a check) through the ledger: the summary, the CLI's JSON and its table
    count the suspects, and a re-run that is no longer suspect stops counting."""
    from farm.cli import app
    from farm.scheduler.ledger import JobState, Ledger
    from farm.scheduler.plan import RunSettings, make_job
    from farm.settings import FarmSettings
    from farm.worker.finish import result_fields

    led = Ledger(redis_server.client(), FarmSettings())  # type: ignore[attr-defined]
    run = RunSettings(name="gt", dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=tmp_path)
    led.create_run(run)
    jobs = {
        "bad_a": make_job(run, "train", "seqA", 0, 0, 10, 10),
        "good_a": make_job(run, "train", "seqA", 1, 0, 10, 10),
        "bad_b": make_job(run, "test", "seqB", 0, 0, 10, 10),
        "unchecked": make_job(run, "test", "seqB", 1, 0, 10, 10),
    }
    led.add_jobs(jobs.values(), enqueue=True)
    bad, good = [0.5] * 8 + [0.01] * 2, [0.01] * 10

    def complete(key: str, result: JobResult) -> None:
        jid = jobs[key].job_id
        tok = uuid.uuid4().hex
        assert led.claim(jid, "w1", tok).ok
        fields = result_fields(result, output=str(jobs[key].output), log_path=None)
        assert led.complete(jid, tok, fields)[0]

    complete("bad_a", _result(jobs["bad_a"].spec, bad))
    complete("good_a", _result(jobs["good_a"].spec, good))
    complete("bad_b", _result(jobs["bad_b"].spec, bad))
    plain = _result(jobs["unchecked"].spec, good).model_copy(update={"ground_truth": None})
    complete("unchecked", plain)
    assert led.summary("gt").gt_suspect == 2
    rec = led.job(jobs["bad_a"].job_id)
    assert rec and rec.gt_suspect and rec.ground_truth and rec.ground_truth.over_frames == 8

    runner = CliRunner()

    def status(*args: str) -> tuple[int, str]:
        argv = ["status", *args, "--redis", redis_server.url]  # type: ignore[attr-defined]
        res = runner.invoke(app, argv, env={"COLUMNS": "220"})
        return res.exit_code, res.stdout

    code, out = status("--json")
    assert code == 0, out
    st = json.loads(out)
    assert st["gt_suspect"] == 2 and st["by_state"]["succeeded"] == 4
    assert {g["name"]: g["gt_suspect"] for g in st["sequences"]} == {
        "test/seqB": 1,
        "train/seqA": 1,
    }
    assert {g["name"]: g["gt_suspect"] for g in st["splits"]} == {"test": 1, "train": 1}
    code, out = status()
    assert code == 0 and "gt suspect 2" in out and "gt suspect" in out.split("by split")[1]
    # The operator re-runs seqA's suspect (excluded, re-queued); it comes back clean.
    led.exclude(jobs["bad_a"].job_id, "other", who="ops")
    assert led.requeue([jobs["bad_a"].job_id]) == [jobs["bad_a"].job_id]
    assert led.state(jobs["bad_a"].job_id) is JobState.QUEUED
    code, out = status("--json")
    assert json.loads(out)["gt_suspect"] == 1
    complete("bad_a", _result(jobs["bad_a"].spec, good))
    code, out = status("--json")
    st = json.loads(out)
    assert st["gt_suspect"] == 1
    assert {g["name"]: g["gt_suspect"] for g in st["sequences"]}["train/seqA"] == 0
    assert led.gt_suspects("gt") == [jobs["bad_b"].job_id]
