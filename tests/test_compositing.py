"""Alpha-over compositing and the output layout (OpenCV and files only, no Blender)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from farm_testing import verify_checksums

from farm.compositing import alpha_over
from farm.contract import JobResult, JobSpec, StopReason
from farm.errors import DataError
from farm.storage.layout import (
    ManifestFrame,
    promote,
    read_manifest,
    staging_dir,
    video_dir,
    write_manifest,
)


def _photo(h: int = 40, w: int = 30) -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


def _render(h: int, w: int) -> np.ndarray:
    """RGBA (BGRA) uint8: left third empty, middle half-transparent red, right opaque blue."""
    im = np.zeros((h, w, 4), np.uint8)
    im[:, w // 3 : 2 * w // 3] = (0, 0, 255, 128)
    im[:, 2 * w // 3 :] = (255, 0, 0, 255)
    return im


def test_alpha_over_values() -> None:
    photo = _photo()
    rgba = _render(40, 30).astype(np.float32) / 255.0
    comp, alpha = alpha_over.alpha_over(rgba, photo)
    np.testing.assert_array_equal(comp[:, :10], photo[:, :10])  # no blanket: the photo
    np.testing.assert_array_equal(comp[:, 20:], np.broadcast_to([255, 0, 0], (40, 10, 3)))
    a = 128 / 255
    expected = np.round(a * np.array([0, 0, 255.0]) + (1 - a) * photo[:, 10:20])
    assert np.abs(comp[:, 10:20].astype(float) - expected).max() <= 1
    assert alpha[:, :10].max() == 0.0 and alpha[:, 20:].min() == 1.0


def test_alpha_over_resizes_a_smaller_render() -> None:
    photo = _photo(80, 60)
    comp, alpha = alpha_over.alpha_over(_render(40, 30).astype(np.float32) / 255.0, photo)
    assert comp.shape == photo.shape and alpha.shape == (80, 60)
    np.testing.assert_array_equal(comp[:, :15], photo[:, :15])
    # premultiplied resize: no dark fringe where opaque blue meets transparent
    assert comp[:, 50:, 0].min() == 255


def test_composite_video_writes_frames_masks_preview(tmp_path: Path) -> None:
    renders, sources = tmp_path / "job", tmp_path / "src"
    renders.mkdir()
    sources.mkdir()
    paths = []
    for f in (7, 8, 9):
        cv2.imwrite(str(renders / f"render_{f:05d}.png"), _render(40, 30))
        p = sources / f"image_{f:05d}.jpg"
        cv2.imwrite(str(p), _photo())
        paths.append(p)
    out = tmp_path / "video"
    done = alpha_over.composite_video(renders, "render_{frame:05d}.png", [7, 8, 9], paths, out)
    assert [c.frame for c in done] == [7, 8, 9]
    for c in done:
        assert (out / c.image).name == f"image_{c.frame:05d}.jpg"
        mask = cv2.imread(str(out / c.mask), cv2.IMREAD_UNCHANGED)
        assert mask.shape == (40, 30) and mask[:, :10].max() == 0 and mask[:, 20:].min() == 255
        assert c.coverage == pytest.approx((10 * 128 / 255 + 10) / 30, abs=0.01)
    assert cv2.imread(str(out / alpha_over.PREVIEW_NAME)) is not None


def test_missing_source_frame_is_named(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "render_00000.png"), _render(4, 4))
    missing = tmp_path / "nope" / "image_00000.jpg"
    with pytest.raises(DataError, match="nope/image_00000.jpg"):
        alpha_over.composite_frame(tmp_path / "render_00000.png", missing, 0, tmp_path / "o")


def _spec(tmp_path: Path) -> JobSpec:
    return JobSpec(
        dataset_root=tmp_path,
        smpl_dir=tmp_path,
        split="test",
        sequence="seq_00",
        subject=1,
        start_frame=48,
        seed=3,
        output_dir=tmp_path / "work",
    )


def _result(spec: JobSpec) -> JobResult:
    return JobResult(
        spec_digest=spec.digest(),
        video=spec.video_name,
        frames_written=[48],
        stop_frame=49,
        stop_reason=StopReason.BLANKET_FELL_OFF,
        blanket_color=(0.1, 0.2, 0.3),
        versions={"blender": "5.0.1"},
    )


def test_layout_names_and_unsafe_names(tmp_path: Path) -> None:
    assert (
        video_dir(tmp_path, "train", "seq", "seq_s0_f00000") == tmp_path / "train/seq/seq_s0_f00000"
    )
    assert staging_dir(tmp_path, "v", "abc") == tmp_path / ".staging/v.abc"
    for bad in ("../x", "a/b", "..", ""):
        with pytest.raises(ValueError):
            video_dir(tmp_path, "train", bad, "v")
    with pytest.raises(ValueError):
        video_dir(tmp_path, "nope", "s", "v")


def test_manifest_roundtrip_checksums_and_promote(tmp_path: Path) -> None:
    spec = _spec(tmp_path)
    out = tmp_path / "out"
    staging = staging_dir(out, spec.video_name, "t1")
    (staging / "masks").mkdir(parents=True)
    cv2.imwrite(str(staging / "image_00048.jpg"), _photo())
    cv2.imwrite(str(staging / "masks/image_00048.png"), np.zeros((4, 4), np.uint8))
    frames = [
        ManifestFrame(frame=48, image="image_00048.jpg", mask="masks/image_00048.png", coverage=0.0)
    ]
    final = video_dir(out, spec.split, spec.sequence, spec.video_name)
    with pytest.raises(ValueError, match="meta.json"):
        promote(staging, final)  # not complete yet
    write_manifest(staging, spec, _result(spec), frames, extra_versions={"opencv": cv2.__version__})
    assert promote(staging, final)
    assert not staging.exists()
    m = read_manifest(final)
    assert m.spec == spec and m.result.stop_frame == 49
    assert set(m.checksums) == {"image_00048.jpg", "masks/image_00048.png"}
    assert m.versions["opencv"] == cv2.__version__ and m.versions["blender"] == "5.0.1"
    assert verify_checksums(final) == []
    (final / "image_00048.jpg").write_bytes(b"tampered")
    assert verify_checksums(final) == ["image_00048.jpg"]

    # a second attempt of the same video never replaces the first
    other = staging_dir(out, spec.video_name, "t2")
    other.mkdir(parents=True)
    write_manifest(other, spec, _result(spec), [])
    assert promote(other, final) is False
    assert other.exists() and (final / "image_00048.jpg").exists()


def test_read_manifest_errors_name_the_file(tmp_path: Path) -> None:
    (tmp_path / "meta.json").write_text('{"video": 3}')
    with pytest.raises(DataError, match="meta.json"):
        read_manifest(tmp_path)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_box_compositing_is_byte_identical_to_the_whole_frame(tmp_path: Path, dtype) -> None:
    """Blending only the blanket's box gives the bytes of blending the whole frame: a
    pixel of alpha 0 keeps the photo's value exactly, for every value 0..255."""
    rng = np.random.default_rng(3)
    h, w = 64, 48
    top = 255 if dtype is np.uint8 else 65535
    photo = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    photo[0, :, 0] = np.arange(w) * 5  # many values outside the box
    photo.reshape(-1, 3)[:256, 1] = np.arange(256)
    render = np.zeros((h, w, 4), dtype=dtype)
    render[20:41, 10:30] = rng.integers(0, top + 1, (21, 20, 4)).astype(dtype)
    render[25, 12, 3] = top  # fully opaque
    render[30, 15, 3] = 0  # a transparent hole inside the box
    png = tmp_path / "render.png"
    assert cv2.imwrite(str(png), render)
    whole = alpha_over.alpha_over(alpha_over.read_render(png), photo)
    box = alpha_over.alpha_over_box(png, photo)
    assert np.array_equal(whole[0], box[0])
    assert np.array_equal(whole[1], box[1])
    assert float(whole[1].mean()) == float(box[1].mean())  # the coverage, to the bit
    assert np.array_equal(box[0][:20], photo[:20])


def test_box_compositing_of_an_empty_or_scaled_render(tmp_path: Path) -> None:
    photo = np.full((32, 24, 3), 77, dtype=np.uint8)
    empty = tmp_path / "empty.png"
    assert cv2.imwrite(str(empty), np.zeros((32, 24, 4), dtype=np.uint8))
    comp, alpha = alpha_over.alpha_over_box(empty, photo)
    assert np.array_equal(comp, photo) and not alpha.any()
    half = tmp_path / "half.png"
    small = np.zeros((16, 12, 4), dtype=np.uint8)
    small[4:10, 3:9] = 200
    assert cv2.imwrite(str(half), small)
    whole = alpha_over.alpha_over(alpha_over.read_render(half), photo)
    comp, alpha = alpha_over.alpha_over_box(half, photo)
    assert np.array_equal(whole[0], comp) and np.array_equal(whole[1], alpha)
