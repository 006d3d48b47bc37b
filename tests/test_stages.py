"""Simulate once, render many, with real Blender (``farm job --stage``).

One subject of the sample is simulated alone (``--stage simulate``: the cloth track,
no render), rendered from that track twice (``--stage render``, variants 0 and 1) and,
for comparison, simulated and rendered in one process (``--stage all``, the same seed
as variant 0). The split video must be the combined one (the same frames, pixel for
pixel up to Cycles' float noise), the render stage must not have run the cloth solver
(its result times no settle and no simulation, its log has no settle step), and the
two variants differ in colour only: the same cloth track (by checksum), the same masks.

The track file itself (checksummed ``.npz``) is tested without Blender.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from farm_testing import farm_job_on_pair

from farm.contract import JobResult, JobSpec, JobStage, variant_seed, video_name
from farm.errors import DataError
from farm.scene.cloth_track import ClothTrack, read_track, write_track
from farm.scene.geometry import BedAxes
from farm.scene.job_inputs import JobInputs
from farm.storage.layout import read_manifest

PAIR = "courtyard_pair_00"
SPLIT = "test"
FRAMES = 3


def _track(n: int = 3, grid: int = 4) -> ClothTrack:
    rng = np.random.default_rng(1)
    return ClothTrack(
        video="seq_s0_f00000", spec_digest="abc", grid=grid, width_m=1.5, length_m=2.0,
        frames=np.arange(n, dtype=np.int32) + 10,
        vertices=rng.normal(size=(n, (grid + 1) ** 2, 3)).astype(np.float32),
        min_body_distance_m=np.full(n, 0.01, dtype=np.float32),
        coverage=np.full(n, 0.7, dtype=np.float32), settle_frames=24,
        settle_residual_m_s=0.02, stop_reason="frame_limit", stop_frame=13,
        message="frame limit", timings={"settle_s": 1.5},
    )  # fmt: skip


def test_a_cloth_track_round_trips_and_refuses_a_changed_byte(tmp_path: Path) -> None:
    path = tmp_path / "t" / "seq.npz"
    digest = write_track(path, _track())
    back, again = read_track(path)
    assert again == digest and back.video == "seq_s0_f00000" and back.settle_frames == 24
    assert np.array_equal(back.vertices, _track().vertices) and back.vertices.dtype == np.float32
    assert list(back.frames) == [10, 11, 12] and back.stop_frame == 13
    assert not list(path.parent.glob("*.tmp"))
    # One vertex changed on disk: the checksum names the file and the field.
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["vertices"] = arrays["vertices"].copy()
    arrays["vertices"][0, 0, 0] += 1e-3
    np.savez(path, **arrays)
    with pytest.raises(DataError, match=r"seq\.npz, key 'sha256'"):
        read_track(path)
    path.write_bytes(path.read_bytes()[:200])  # cut short
    with pytest.raises(DataError, match="seq.npz"):
        read_track(path)
    with pytest.raises(DataError, match="no such file"):
        read_track(tmp_path / "missing.npz")
    with pytest.raises(ValueError, match="needs vertices of shape"):
        ClothTrack(**{**_track().__dict__, "grid": 5})


def _body_cache(tmp_path: Path, frames: list[int]) -> JobInputs:
    n = len(frames)
    return JobInputs(
        frames=np.array(frames, np.int64), valid=np.ones(n, bool),
        vertices=np.full((n, 5, 3), 0.5, np.float32), joints=np.zeros((n, 24, 3), np.float32),
        faces=np.array([[0, 1, 2]], np.int32), cam_R=np.repeat(np.eye(3)[None], n, axis=0),
        cam_t=np.zeros((n, 3)), K=np.eye(3), width=180, height=320,
        image_paths=tuple(str(tmp_path / f"image_{f:05d}.jpg") for f in frames),
        gender="female",
    )  # fmt: skip


def test_a_track_carries_its_bed_axes_and_body_cache_under_its_checksum(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    axes = BedAxes(
        origin=np.array([0.1, 0.2, 0.3]), away=np.array([0.0, 0.0, 1.0]),
        up=np.array([0.0, 1.0, 0.0]), right=np.array([1.0 / 3, 0.0, 0.0]), depth_m=0.123456789,
    )  # fmt: skip
    path = tmp_path / "seq.npz"
    track = _track()
    track.bed_axes, track.inputs = axes, _body_cache(tmp_path, [10, 11, 12])
    write_track(path, track)
    back, _ = read_track(path)
    assert back.bed_axes is not None and back.inputs is not None
    for name in ("origin", "away", "up", "right"):  # exact: a float's repr reads back
        assert np.array_equal(getattr(back.bed_axes, name), getattr(axes, name))
    assert back.bed_axes.depth_m == axes.depth_m
    assert np.array_equal(back.inputs.vertices, track.inputs.vertices)
    assert back.inputs.image_paths == track.inputs.image_paths and back.inputs.gender == "female"
    # The body cache is under the checksum: one changed byte in it is refused.
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    cache = arrays["inputs_npz"].copy()
    cache[-100] ^= 1
    np.savez(path, **{**arrays, "inputs_npz": cache})
    with pytest.raises(DataError, match=r"seq\.npz, key 'sha256'"):
        read_track(path)
    # A body cache of other frames than the track's is refused, naming it.
    track.inputs = _body_cache(tmp_path, [10, 11, 13])
    write_track(path, track)
    with pytest.raises(DataError, match="key 'inputs_npz'"):
        read_track(path)
    # A track of another layout version (version 1 had neither the axes nor the cache)
    # is refused, naming the file, the field and the version expected.
    monkeypatch.setattr("farm.scene.cloth_track.TRACK_VERSION", 1)
    write_track(path, _track())
    monkeypatch.undo()
    expected = r"seq\.npz, key 'version': expected cloth track version 2 .*, got 1$"
    with pytest.raises(DataError, match=expected):
        read_track(path)


def test_a_stage_job_needs_a_track_and_a_variant_has_its_own_seed_and_name() -> None:
    base = dict(
        dataset_root="/d", smpl_dir="/m", split="test", sequence="s", subject=0,
        start_frame=0, seed=7, output_dir="/o",
    )  # fmt: skip
    with pytest.raises(ValueError, match="needs a cloth_track"):
        JobSpec(**base, stage=JobStage.RENDER)
    spec = JobSpec(**base, stage=JobStage.RENDER, cloth_track="/t.npz", variant=2)
    assert spec.video_name == "s_s0_f00000_v2" and spec.track_name == "s_s0_f00000"
    assert video_name("s", 0, 0) == "s_s0_f00000"
    assert variant_seed(7, 0) == 7 and variant_seed(7, 1) != variant_seed(7, 2) != 7
    # A combined job's digest is what it was before stages existed.
    assert JobSpec(**base).digest() == JobSpec(**base, variant=0).digest()
    assert JobSpec(**base).digest() != spec.digest()


def _job(sample_root, out: Path, *extra: str) -> str:
    """``farm job`` of this file's :data:`FRAMES` (grid 12, half scale) into ``out``."""
    args = ["--frames", str(FRAMES), "--grid", "12", "--scale", "0.5", *extra]
    return farm_job_on_pair(sample_root, out, *args)


def _job_dir(out: Path, name: str) -> Path:
    """The work folder of the one job of ``out`` named ``name`` (``<name>.<token>``)."""
    (job_dir,) = [p for p in (out / ".work").iterdir() if p.name.rsplit(".", 1)[0] == name]
    return job_dir


def _result(out: Path, name: str) -> JobResult:
    return JobResult.model_validate_json((_job_dir(out, name) / "result.json").read_text())


def _log(out: Path, name: str) -> str:
    return (_job_dir(out, name) / "job.log").read_text()


@pytest.mark.blender
def test_simulate_once_render_twice_matches_the_combined_job(sample_root, tmp_path: Path) -> None:
    name = f"{PAIR}_s0_f00000"
    split_out, combined_out = tmp_path / "split", tmp_path / "combined"
    _job(sample_root, split_out, "--stage", "simulate")
    track_path = split_out / ".farm" / "tracks" / "local" / SPLIT / f"{name}.npz"
    track, digest = read_track(track_path)
    sim = _result(split_out, f"{name}.sim")
    assert sim.stage is JobStage.SIMULATE and sim.cloth_track_sha256 == digest
    assert list(track.frames) == sim.frames_written and len(track.frames) == FRAMES
    assert sim.timings.render_s == 0 and sim.timings.settle_s > 0
    assert not list(_job_dir(split_out, f"{name}.sim").glob("render_*.png"))  # none rendered
    assert not (split_out / SPLIT).exists()  # and nothing promoted

    _job(sample_root, split_out, "--stage", "render")
    _job(sample_root, split_out, "--stage", "render", "--variant", "1")
    _job(sample_root, combined_out)
    v0, v1 = _result(split_out, name), _result(split_out, f"{name}_v1")
    both = _result(combined_out, name)
    # The render stage ran no cloth solver: no settle, no simulation, in time or in log.
    for r in (v0, v1):
        assert r.stage is JobStage.RENDER and r.cloth_track_sha256 == digest
        assert r.timings.settle_s == 0 and r.timings.simulate_s == 0 and r.timings.render_s > 0
        assert r.settle_frames == track.settle_frames == both.settle_frames
    assert '"stage":"settle"' not in _log(split_out, name)
    assert '"stage":"settle"' in _log(combined_out, name)
    assert both.timings.simulate_s > 0
    # The split video is the combined one: same frames, same stop, same checks.
    assert v0.frames_written == both.frames_written == sim.frames_written
    assert (v0.stop_reason, v0.stop_frame) == (both.stop_reason, both.stop_frame)
    assert v0.blanket_color == both.blanket_color and v1.blanket_color != v0.blanket_color
    assert np.allclose(v0.min_body_distance_m, both.min_body_distance_m, atol=1e-5)
    seq_dir = SPLIT + "/" + PAIR
    for frame in range(FRAMES):
        img = f"image_{frame:05d}.jpg"
        a = cv2.imread(str(split_out / seq_dir / name / img)).astype(float)
        b = cv2.imread(str(combined_out / seq_dir / name / img)).astype(float)
        assert a.shape == b.shape
        assert np.abs(a - b).mean() < 0.5, f"frame {frame}: split and combined differ"
        m0 = cv2.imread(str(split_out / seq_dir / name / "masks" / f"image_{frame:05d}.png"), 0)
        m1 = cv2.imread(
            str(split_out / seq_dir / f"{name}_v1" / "masks" / f"image_{frame:05d}.png"), 0
        )
        inter, union = np.logical_and(m0 > 127, m1 > 127).sum(), np.logical_or(m0 > 127, m1 > 127)
        assert union.sum() > 0 and inter / union.sum() > 0.97, "the variants' blankets differ"
        c0 = cv2.imread(str(split_out / seq_dir / name / img)).astype(float)
        c1 = cv2.imread(str(split_out / seq_dir / f"{name}_v1" / img)).astype(float)
        inside = m0 > 127
        assert np.abs(c0[inside] - c1[inside]).mean() > 10, "the variants' colours are alike"
    manifest = read_manifest(split_out / seq_dir / f"{name}_v1")
    assert manifest.spec.variant == 1 and manifest.spec.stage is JobStage.RENDER
    assert json.loads((split_out / seq_dir / name / "meta.json").read_text())


def test_each_kind_of_worker_consumes_its_queues() -> None:
    from farm.broker.queues import farm_queues, worker_queues

    assert farm_queues("q") == ["q", "q.simulate", "q.render"]
    assert worker_queues("q", "all") == ["q", "q.simulate", "q.render"]
    # A render worker has the GPU: it takes the combined jobs of unsplit runs too.
    assert worker_queues("q", "render") == ["q.render", "q"]
    assert worker_queues("q", "simulate") == ["q.simulate"]
    with pytest.raises(ValueError, match="stage must be"):
        worker_queues("q", "bake")


@pytest.mark.blender
def test_a_render_needs_neither_the_sequence_file_nor_the_body_model(tmp_path: Path) -> None:
    """The render stage reads the bodies and cameras of its frames from the track's body
    cache: with the sequence file and the SMPL models gone after the simulation, the
    render still makes the video (and computes no body, so imports no torch)."""
    from farm.sample import write_sample

    sample = write_sample(tmp_path / "sample", n_frames=8, width=180, height=320, seed=0)
    out = tmp_path / "split"
    _job(sample, out, "--stage", "simulate")
    name = f"{PAIR}_s0_f00000"
    sim_dir = _job_dir(out, f"{name}.sim")
    sim_spec = JobSpec.model_validate_json((sim_dir / "job.json").read_text())
    track_path = sim_spec.cloth_track
    assert track_path is not None
    track, _ = read_track(track_path)
    assert track.inputs is not None and track.bed_axes is not None
    assert list(track.inputs.frames) == list(track.frames)
    for pkl in (sample.dataset_root / "sequenceFiles").rglob("*.pkl"):
        pkl.unlink()
    shutil.rmtree(sample.smpl_dir)
    work = tmp_path / "render"
    spec = sim_spec.for_stage(JobStage.RENDER, track_path).model_copy(
        update={"output_dir": work, "frame_limit": len(track.frames)}
    )
    work.mkdir()
    (work / "job.json").write_text(spec.model_dump_json())
    probe = "import runpy, sys; runpy.run_module('blender_jobs', run_name='__main__')"
    check = f"import sys; sys.argv = ['blender_jobs', {str(work / 'job.json')!r}]; {probe}"
    done = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", check],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr[-3000:]
    result = JobResult.model_validate_json((work / "result.json").read_text())
    assert result.stage is JobStage.RENDER and result.frames_written == list(track.frames)
    assert all((work / f"render_{f:05d}.png").is_file() for f in track.frames)
    imported = {line.split("|")[-1].strip() for line in done.stderr.splitlines() if "|" in line}
    assert "torch" not in imported and "smplx" not in imported


def test_a_body_cache_is_used_only_with_images_under_the_dataset_root(tmp_path: Path) -> None:
    """The cached image paths come from a file and are read: one that leaves the spec's
    dataset root (``..``) makes the render compute its inputs instead; a dataset whose
    image folder is a link to other storage still uses its cache."""
    from blender_jobs.job_file import _body_cache as cache_of

    data = tmp_path / "data"
    (data / "imageFiles").mkdir(parents=True)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (data / "imageFiles" / "seq").symlink_to(elsewhere)
    track = _track()
    track.inputs = _body_cache(data / "imageFiles" / "seq", [10, 11, 12])
    path = tmp_path / "track.npz"
    write_track(path, track)
    spec = JobSpec(
        dataset_root=data, smpl_dir=tmp_path, split="test", sequence="seq", subject=0,
        start_frame=10, seed=1, output_dir=tmp_path / "o", stage=JobStage.RENDER,
        cloth_track=path,
    )  # fmt: skip
    cached = cache_of(spec)
    assert cached is not None and cached.image_paths == track.inputs.image_paths
    outside = [
        str(data / "imageFiles" / ".." / ".." / "x" / f"image_{f:05d}.jpg") for f in (10, 11, 12)
    ]
    track.inputs = dataclasses.replace(track.inputs, image_paths=tuple(outside))
    write_track(path, track)
    assert cache_of(spec) is None
    assert cache_of(spec.model_copy(update={"stage": JobStage.ALL})) is None
