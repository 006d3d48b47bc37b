"""Frame k is 3DPW's image k; ``img_frame_ids`` are 60 Hz pose indices, not image numbers.

The sample writes ``img_frame_ids`` as the real files do (rows of ``poses_60Hz`` /
``trans_60Hz``, about twice the frame index), so any code that still opened
``image_{img_frame_ids[k]:05d}.jpg`` would read a different (or no) image. The last
test runs one real Blender job on it and checks that every composited frame k is
source image k wherever the blanket is not.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
from farm_testing import copy_dataset_root, raw_sequence, tiny_run

from farm.compositing import FRAME_NAME, MASK_DIR, MASK_NAME
from farm.dataset.threedpw import image_path, load_sequence
from farm.errors import DataError

PAIR = "courtyard_pair_00"
SOLO = "outdoors_solo_00"


# --- the reader ----------------------------------------------------------------------


@pytest.mark.parametrize("name", [PAIR, SOLO])
def test_reader_opens_image_k_for_frame_k(sample_root, name: str) -> None:
    raw = raw_sequence(sample_root, name)
    ids = np.asarray(raw["img_frame_ids"])
    n = sample_root.n_frames
    # The sample's ids run at 60 Hz: most of them are not image numbers of this video.
    assert ids[-1] >= n and not np.array_equal(ids, np.arange(n))
    seq = load_sequence(sample_root.sequence(name).path)  # checks every frame's image
    np.testing.assert_array_equal(seq.img_frame_ids, ids)
    assert seq.img_frame_ids.dtype == np.int64
    for k in range(n):
        assert seq.image_path(k) == image_path(sample_root.dataset_root, name, k)
        assert seq.image_path(k).name == f"image_{k:05d}.jpg"
        assert seq.image_path(k).is_file()
    with pytest.raises(IndexError):
        seq.image_path(n)
    with pytest.raises(IndexError):
        seq.image_path(-1)


def test_size_comes_from_image_0_not_from_img_frame_ids_0(sample_root, tmp_path: Path) -> None:
    raw = raw_sequence(sample_root, PAIR)
    path = copy_dataset_root(sample_root, tmp_path, raw, PAIR)
    root = path.parents[2]
    first = image_path(root, PAIR, 0)
    img = cv2.imread(str(first))
    cv2.imwrite(str(first), cv2.resize(img, (img.shape[1] * 2, img.shape[0] * 2)))
    seq = load_sequence(path)
    assert (seq.width, seq.height) == (2 * sample_root.width, 2 * sample_root.height)


def test_the_60hz_keys_are_optional(sample_root, tmp_path: Path) -> None:
    raw = raw_sequence(sample_root, PAIR)
    del raw["poses_60Hz"], raw["trans_60Hz"]
    seq = load_sequence(copy_dataset_root(sample_root, tmp_path, raw, PAIR))
    np.testing.assert_array_equal(
        seq.img_frame_ids, raw_sequence(sample_root, PAIR)["img_frame_ids"]
    )


def test_60hz_arrays_just_long_enough_are_accepted(sample_root, tmp_path: Path) -> None:
    raw = raw_sequence(sample_root, PAIR)
    top = int(np.max(raw["img_frame_ids"]))
    for key in ("poses_60Hz", "trans_60Hz"):
        raw[key] = [a[: top + 1] for a in raw[key]]
    assert (
        load_sequence(copy_dataset_root(sample_root, tmp_path, raw, PAIR)).n_frames
        == sample_root.n_frames
    )


def _ids(fn: Callable[[np.ndarray], np.ndarray]) -> Callable[[dict], None]:
    def mutate(raw: dict) -> None:
        raw["img_frame_ids"] = fn(np.array(raw["img_frame_ids"]))

    return mutate


def _decreasing(a: np.ndarray) -> np.ndarray:
    a = a.copy()
    a[7] = a[6] - 1
    return a


def _negative(a: np.ndarray) -> np.ndarray:
    a = a.copy()
    a[0] = -2
    return a


def _fractional(a: np.ndarray) -> np.ndarray:
    a = a.astype(np.float64)
    a[4] += 0.5
    return a


def _shorten(key: str, subject: int, rows: Callable[[int], int]) -> Callable[[dict], None]:
    def mutate(raw: dict) -> None:
        top = int(np.max(raw["img_frame_ids"]))
        raw[key][subject] = raw[key][subject][: rows(top)]

    return mutate


def _past_end(raw: dict) -> None:
    """One id (frame 12) beyond the 60 Hz arrays; the others stay in range."""
    ids = np.array(raw["img_frame_ids"])
    ids[12:] = ids[12:] + len(raw["poses_60Hz"][0])
    raw["img_frame_ids"] = ids


#: case -> (mutation, expected fragments of the message: what was expected, what found)
ID_DAMAGE = {
    "decreasing": (_ids(_decreasing), ("non-decreasing", "at frame 7", "after")),
    "negative": (_ids(_negative), ("non-negative", "-2 at frame 0")),
    "non-integer": (_ids(_fractional), ("integer", "11.5 at frame 4")),
    "past poses_60Hz": (
        _shorten("poses_60Hz", 1, lambda top: top),
        ("below", "'poses_60Hz[1]'", "at frame 39"),
    ),
    "past trans_60Hz": (
        _shorten("trans_60Hz", 0, lambda top: top - 20),
        ("below", "'trans_60Hz[0]'", "at frame 29"),
    ),
    "past both": (_past_end, ("below", "'poses_60Hz[0]'", "at frame 12")),
}


@pytest.mark.parametrize("case", sorted(ID_DAMAGE))
def test_bad_img_frame_ids(sample_root, tmp_path: Path, case: str) -> None:
    mutate, fragments = ID_DAMAGE[case]
    raw = raw_sequence(sample_root, PAIR)
    assert np.array_equal(raw["img_frame_ids"], 2 * np.arange(sample_root.n_frames) + 3)
    mutate(raw)
    path = copy_dataset_root(sample_root, tmp_path, raw, PAIR)
    with pytest.raises(DataError) as err:
        load_sequence(path)
    e = err.value
    assert e.file == str(path) and e.key == "img_frame_ids", str(e)
    msg = str(e)
    assert "60 Hz" in e.expected, msg
    assert e.got is not None, msg
    for f in fragments:
        assert f in msg, msg


# --- the sample ----------------------------------------------------------------------


@pytest.mark.parametrize("name", [PAIR, SOLO])
def test_sample_ids_index_the_60hz_arrays(sample_root, name: str) -> None:
    raw = raw_sequence(sample_root, name)
    n = sample_root.n_frames
    ids = np.asarray(raw["img_frame_ids"])
    assert ids.dtype.kind == "i" and ids.shape == (n,)
    assert ids[0] > 0 and (np.diff(ids) == 2).all()  # 60 Hz rows, from a small offset
    for s in range(len(raw["genders"])):
        p60, t60 = np.asarray(raw["poses_60Hz"][s]), np.asarray(raw["trans_60Hz"][s])
        assert len(p60) == len(t60) > ids.max()
        np.testing.assert_allclose(p60[ids], raw["poses"][s], atol=1e-9)
        np.testing.assert_allclose(t60[ids], raw["trans"][s], atol=1e-9)
        # the rows in between are the 60 Hz samples between two video frames
        mid = p60[ids[:-1] + 1]
        assert not np.allclose(mid, raw["poses"][s][:-1], atol=1e-6)
        between = (raw["trans"][s][:-1] + raw["trans"][s][1:]) / 2
        np.testing.assert_allclose(t60[ids[:-1] + 1], between, atol=1e-9)


# --- a real job and its export: composited frame k is source image k ------------------

START = 6  # not 0, so that a frame's position in the video is not its number either
FRAMES = 4
JPEG_TOL = 6.0  # mean |difference| (grey levels) of a frame re-encoded once more
DILATE_PX = 2


def _image(path: Path) -> np.ndarray:
    im = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert im is not None, path
    return im.astype(np.int16)


def _outside_blanket(mask_path: Path) -> np.ndarray:
    mask = cv2.imread(str(mask_path), cv2.IMREAD_UNCHANGED)
    assert mask is not None and mask.ndim == 2, mask_path
    kernel = np.ones((2 * DILATE_PX + 1, 2 * DILATE_PX + 1), np.uint8)
    return ~cv2.dilate((mask > 0).astype(np.uint8), kernel).astype(bool)


@pytest.fixture(scope="module")
def numbered_job(sample_root, tmp_path_factory):
    """One real Blender job (tiny cloth, grid 20) over frames START .. START+3 of
    subject 0 of the pair, promoted into a farm output root."""
    from farm.dataset.threedpw import load_sequence as load
    from farm.scheduler.plan import make_job
    from farm.storage.layout import promote, staging_dir
    from farm.storage.roots import LocalRoot
    from farm.storage.run_roots import record_run_roots
    from farm.worker.execute import execute_job

    root = tmp_path_factory.mktemp("numbering")
    run = tiny_run(
        "numbering", sample_root.dataset_root, sample_root.smpl_dir, root, frame_limit=FRAMES,
        grid=20,
    )  # fmt: skip
    n = load(sample_root.sequence(PAIR).path).n_frames
    job = make_job(run, "test", PAIR, 0, START, START + FRAMES, n)
    # The tiny cloth is not what this is about: do not let it count as fallen off.
    scene = job.spec.scene.model_copy(update={"falloff_threshold_m": 2.0})
    job = dataclasses.replace(job, spec=job.spec.model_copy(update={"scene": scene}))
    staging = staging_dir(root, job.spec.video_name, "t")
    result = execute_job(job.spec, staging)
    assert result.ok, result.message
    assert result.frames_written == list(range(START, START + FRAMES))
    record_run_roots(LocalRoot(root), job.spec)  # as the worker does before promoting
    assert promote(staging, job.output)
    return root, Path(job.output), result


@pytest.mark.blender
def test_composited_frame_k_is_source_image_k_outside_the_blanket(
    sample_root, numbered_job
) -> None:
    _, video, result = numbered_job
    src_dir = sample_root.dataset_root / "imageFiles" / PAIR
    names = sorted(p.name for p in video.glob("image_*.jpg"))
    assert names == [FRAME_NAME.format(frame=k) for k in result.frames_written]
    ids = np.asarray(raw_sequence(sample_root, PAIR)["img_frame_ids"])
    for k in result.frames_written:
        comp = _image(video / FRAME_NAME.format(frame=k))
        outside = _outside_blanket(video / MASK_DIR / MASK_NAME.format(frame=k))
        assert outside.mean() > 0.3, f"frame {k}: the blanket covers nearly everything"
        assert (~outside).sum() > 50, f"frame {k}: no blanket in the frame"
        src = _image(src_dir / f"image_{k:05d}.jpg")
        assert comp.shape == src.shape
        diff = np.abs(comp - src).max(axis=2)[outside]
        assert diff.mean() < JPEG_TOL / 2 and np.percentile(diff, 99) < 4 * JPEG_TOL, (
            k,
            diff.mean(),
            np.percentile(diff, 99),
        )
        # ... and not any other source image: the neighbours, and the image that
        # img_frame_ids[k] would name (a 60 Hz index, not an image number).
        others = {k - 1, k + 1, int(ids[k])} - {k}
        for j in sorted(others):
            other = src_dir / f"image_{j:05d}.jpg"
            if not other.is_file():
                continue
            wrong = np.abs(comp - _image(other)).max(axis=2)[outside]
            assert wrong.mean() > 2 * diff.mean() + JPEG_TOL / 2, (k, j, wrong.mean(), diff.mean())
        # where the blanket is opaque, the frame did change
        mask = cv2.imread(str(video / MASK_DIR / MASK_NAME.format(frame=k)), -1)
        opaque = mask > 250
        if opaque.sum() > 20:
            assert np.abs(comp - src).max(axis=2)[opaque].mean() > 5


@pytest.mark.blender
def test_export_file_name_of_frame_k_is_image_k(sample_root, numbered_job, tmp_path) -> None:
    from farm.export import ComputedSource, GroundTruthInputs, export
    from farm.labels.labels_file import read_labels

    root, video, result = numbered_job
    labels = read_labels(video)
    assert labels is not None
    assert labels.frames == labels.source_frames == tuple(result.frames_written)
    out = tmp_path / "export"
    export(root, out, ComputedSource(GroundTruthInputs()))
    doc = json.loads((out / "json" / "3DPW_test_new.json").read_text())
    images = [i for i in doc["images"] if i["video"] == video.name]
    assert [i["frame_idx"] for i in images] == result.frames_written
    for img in images:
        k = img["frame_idx"]
        assert img["source_file_name"] == f"image_{k:05d}.jpg"
        assert img["file_name"] == f"{video.name}/image_{k:05d}.jpg"
        exported = out / "imageFiles" / img["sequence"] / img["file_name"]
        assert exported.is_file(), exported
        assert (_image(exported) == _image(video / f"image_{k:05d}.jpg")).all()


@pytest.mark.blender
def test_labels_numbered_by_img_frame_ids_are_refused(sample_root, numbered_job, tmp_path):
    """A labels.npz whose source frames are img_frame_ids (60 Hz pose indices, not image
    numbers) names the wrong images: the export refuses it, naming the file and the
    field."""
    from farm.errors import DataError
    from farm.labels.compute import reference_labels
    from farm.labels.ground_truth import GroundTruthInputs
    from farm.labels.labels_file import read_labels, write_labels
    from farm.storage.finished_videos import entry_from_manifest
    from farm.storage.layout import MANIFEST

    _, video, result = numbered_job
    copy = tmp_path / "test" / PAIR / video.name
    shutil.copytree(video, copy)
    entry = entry_from_manifest(copy / MANIFEST, "x")
    good = read_labels(copy)
    assert reference_labels(GroundTruthInputs(), entry).from_file  # current: used as it is
    ids = raw_sequence(sample_root, PAIR)["img_frame_ids"]
    stale = dataclasses.replace(
        good, source_frames=tuple(int(ids[k]) for k in result.frames_written)
    )
    write_labels(copy, stale)
    expected = r"labels\.npz, key 'header\.source_frames': expected the video's frame numbers"
    with pytest.raises(DataError, match=expected):
        reference_labels(GroundTruthInputs(), entry)
