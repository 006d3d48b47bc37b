"""How long ``farm export`` takes at scale, first and incremental, and per frame.

Builds a synthetic farm output root (manifests of ``--frames`` frames in videos of
``--frames-per-video``, frames and masks hard-linked from one rendered sample frame,
and each video's ``labels.npz`` as the worker writes it, :mod:`farm.labels.labels_file`) and a
synthetic HybrIK 3DPW JSON with one annotation per frame, then times:

1. the first export the old way (occlusion labels from every mask, labels.npz
   ignored) and the first export with the precomputed labels (annotations kept from
   the JSON, frames hard-linked, per-split JSON written), into separate folders;
2. a re-export with nothing changed;
3. a re-export after 1 % of the videos were excluded;
4. a re-export after 1 % more videos finished.

It also times the computed annotations (smplx bodies, joint labels and the rasterized
silhouette coverage) per frame on the generated sample, from the masks and from the
video's labels.npz, the part that is paid once per video and cached afterwards.
Prints a table.

    .venv/bin/python bench/bench_export.py [--frames 100000] [--frames-per-video 100]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pickle
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import orjson
from rich.console import Console
from rich.table import Table

from farm.contract import JobResult, JobSpec, StopReason
from farm.export import (
    ComputedSource,
    ExportOptions,
    GroundTruthInputs,
    HybrikJsonSource,
    JsonExclusions,
    Verdict,
    export,
    write_exclusions,
)
from farm.labels.camera import cam_to_pixels
from farm.labels.compute import compute_video_labels
from farm.labels.labels_file import SubjectLabels, VideoLabels, write_labels
from farm.labels.occlusion import blanket_pixels, joint_pixels, visibility_at
from farm.sample import write_sample
from farm.storage.finished_videos import entry_from_manifest
from farm.storage.layout import MANIFEST, ManifestFrame, VideoManifest

#: (sequence, frame) -> the user JSON's smpl joints, h36m joints, focal, princpt.
UserJoints = dict[tuple[str, int], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]

SPLITS = ("train", "validation", "test")
VIDEOS_PER_SEQUENCE = 10


def _manifest(
    folder: Path,
    split: str,
    seq: str,
    start: int,
    frames: list[int],
    *,
    subject: int = 0,
    dataset_root: Path = Path("/nonexistent/3DPW"),
    smpl_dir: Path = Path("/nonexistent/smpl"),
) -> None:
    spec = JobSpec(
        run="bench",
        dataset_root=dataset_root,
        smpl_dir=smpl_dir,
        split=split,
        sequence=seq,
        subject=subject,
        start_frame=start,
        seed=1,
        output_dir=Path("/nonexistent/work"),
    )
    result = JobResult(
        spec_digest=spec.digest(),
        video=spec.video_name,
        frames_written=frames,
        stop_reason=StopReason.END_OF_SEQUENCE,
        blanket_color=(0.5, 0.5, 0.5),
    )
    m = VideoManifest(
        video=spec.video_name,
        split=split,
        sequence=seq,
        subject=subject,
        spec=spec,
        result=result,
        settings={},
        versions={},
        frames=[
            ManifestFrame(
                frame=f, image=f"image_{f:05d}.jpg", mask=f"masks/image_{f:05d}.png", coverage=0.2
            )
            for f in frames
        ],
        checksums={},
        created_at="2024-01-01T00:00:00+00:00",
    )
    (folder / MANIFEST).write_text(m.model_dump_json())


def _labels(seq: str, frames: list[int], user: UserJoints, blanket: np.ndarray) -> VideoLabels:
    """The labels.npz the worker would write for the user JSON's joints on ``blanket``."""
    size = (blanket.shape[1], blanket.shape[0])
    flat = blanket.ravel()
    cols: dict[str, list] = {k: [] for k in ("sp", "so", "hp", "ho", "j", "h")}
    for f in frames:
        j, h, focal, princpt = user[(seq, f)]
        cols["j"].append(j)
        cols["h"].append(h)
        for name, pts in (("s", j), ("h", h)):
            uvd = cam_to_pixels(pts, focal, princpt)
            pix = joint_pixels(uvd[:, :2], uvd[:, 2], blanket.shape, size)
            cols[name + "p"].append(pix)
            cols[name + "o"].append(visibility_at(pix, flat).occluded)
    n = len(frames)
    return VideoLabels(
        frames=tuple(frames), source_frames=tuple(frames), image_size=size,
        mask_shape=blanket.shape,  # type: ignore[arg-type]
        focal=tuple(focal), princpt=tuple(princpt), inputs="bench",  # type: ignore[arg-type]
        subjects=(
            SubjectLabels(
                person=0, gender="male", betas=np.zeros(10), valid=np.ones(n, bool),
                labelled=np.ones(n, bool), pose_cam=np.zeros((n, 72)),
                trans_cam=np.zeros((n, 3)), joints_cam=np.array(cols["j"]),
                h36m_cam=np.array(cols["h"]), joint_2d=np.zeros((n, 18, 3)),
                bbox=np.tile([10.0, 20.0, 80.0, 200.0], (n, 1)),
                smpl_pixel=np.array(cols["sp"]), smpl_occluded=np.array(cols["so"]),
                h36m_pixel=np.array(cols["hp"]), h36m_occluded=np.array(cols["ho"]),
                coverage=np.zeros(n), silhouette_area=np.full(n, -1),
                gt_error=np.full(n, np.nan),  # no detections (joint_2d zeros): no evidence
            ),
        ),
    )  # fmt: skip


def _video(
    farm: Path, split: str, seq: str, k: int, fpv: int, jpg: Path, png: Path,
    user: UserJoints, blanket: np.ndarray,
) -> None:  # fmt: skip
    start = k * fpv
    name = f"{seq}_s0_f{start:05d}"
    folder = farm / split / seq / name
    (folder / "masks").mkdir(parents=True)
    frames = list(range(start, start + fpv))
    for f in frames:
        os.link(jpg, folder / f"image_{f:05d}.jpg")
        os.link(png, folder / "masks" / f"image_{f:05d}.png")
    write_labels(folder, _labels(seq, frames, user, blanket))
    _manifest(folder, split, seq, start, frames)


def _computed_farm(
    work: Path, videos: list[tuple[str, str, int]], fpv: int, jpgs: list[Path], pngs: list[Path]
) -> Path:
    """A farm for the computed annotations: every sequence a copy of the sample's
    two-person sequence file (so each is hashed on its own, like 3DPW's files), every
    video with the labels.npz the worker writes (computed once per frame range with
    smplx and the masks, then given each sequence's input digest)."""
    sample = write_sample(
        work / "sample_long", n_frames=VIDEOS_PER_SEQUENCE * fpv, width=180, height=320
    )
    # The bench's own file, written by farm.sample a moment ago: trusted, so plain pickle.
    source_pkl = sample.dataset_root / "sequenceFiles" / "test" / "courtyard_pair_00.pkl"
    with source_pkl.open("rb") as fh:
        sequence_doc = pickle.load(fh, encoding="latin1")  # noqa: S301
    farm = work / "farm_computed"
    dataset = GroundTruthInputs()
    labels_by_k: dict[int, VideoLabels] = {}
    for i, (split, seq, k) in enumerate(videos):
        pkl = sample.dataset_root / "sequenceFiles" / split / f"{seq}.pkl"
        if not pkl.exists():  # the same sequence under another name (its file says it)
            pkl.parent.mkdir(parents=True, exist_ok=True)
            with pkl.open("wb") as fh:
                pickle.dump({**sequence_doc, "sequence": seq}, fh, protocol=2)
            images = sample.dataset_root / "imageFiles" / seq
            images.mkdir(parents=True)
            os.link(jpgs[0], images / "image_00000.jpg")  # its size is read from the first
        start = k * fpv
        folder = farm / split / seq / f"{seq}_s0_f{start:05d}"
        (folder / "masks").mkdir(parents=True)
        frames = list(range(start, start + fpv))
        for f in frames:
            os.link(jpgs[i % 64], folder / f"image_{f:05d}.jpg")
            os.link(pngs[i % 64], folder / "masks" / f"image_{f:05d}.png")
        _manifest(
            folder, split, seq, start, frames,
            dataset_root=sample.dataset_root, smpl_dir=sample.smpl_dir,
        )  # fmt: skip
        entry = entry_from_manifest(folder / MANIFEST, "")
        if k not in labels_by_k:
            labels_by_k[k] = compute_video_labels(dataset, entry)
        labels = dataclasses.replace(labels_by_k[k], inputs=dataset.geometry_digest(entry))
        write_labels(folder, labels)
    return farm


def _sequences(n_videos: int) -> list[tuple[str, str, int]]:
    """(split, sequence, k) of each video."""
    return [
        (
            SPLITS[(i // VIDEOS_PER_SEQUENCE) % 3],
            f"bench_{i // VIDEOS_PER_SEQUENCE:04d}",
            i % VIDEOS_PER_SEQUENCE,
        )
        for i in range(n_videos)
    ]


def _user_json(
    path: Path, videos: list[tuple[str, str, int]], fpv: int, w: int, h: int
) -> UserJoints:
    """One image and one annotation per source frame, HybrIK's fields and sizes."""
    rng = np.random.default_rng(0)
    base = rng.normal(scale=0.3, size=(24, 3)) + [0.0, 0.0, 4.0]
    h36m = rng.normal(scale=0.3, size=(17, 3)) + [0.0, 0.0, 4.0]
    f, c = np.array([w * 1.1, w * 1.1]), np.array([w / 2, h / 2])
    images, anns = [], []
    joints: UserJoints = {}
    for _, seq, k in videos:
        for frame in range(k * fpv, (k + 1) * fpv):
            iid = len(images) + 1
            images.append(
                {"id": iid, "file_name": f"image_{frame:05d}.jpg", "sequence": seq, "width": w,
                 "height": h, "cam_param": {"focal": f.tolist(), "princpt": c.tolist()}}
            )  # fmt: skip
            j = base + rng.normal(scale=0.01, size=base.shape)
            uvd = np.c_[j[:, :2] / j[:, 2:] * f + c, j[:, 2]]
            joints[(seq, frame)] = (np.round(j, 6), np.round(h36m, 6), f, c)
            anns.append(
                {"id": iid, "image_id": iid, "person_id": 0, "bbox": [10.0, 20.0, 80.0, 200.0],
                 "smpl_param": {"shape": np.round(rng.normal(size=10), 6).tolist(),
                                "pose": np.round(rng.normal(scale=0.2, size=72), 6).tolist(),
                                "trans": [0.1, 0.2, 4.0], "gender": "male"},
                 "smpl_joint_cam": np.round(j, 6).tolist(),
                 "smpl_joint_img": np.round(uvd, 6).tolist(),
                 "h36m_joints": np.round(h36m, 6).tolist(),
                 "fitted_3d_pose": np.round(j, 6).tolist()}
            )  # fmt: skip
    path.write_bytes(orjson.dumps({"images": images, "annotations": anns}))
    return joints


def _computed_per_frame(sample, work: Path) -> tuple[float, float, float, int]:
    """Seconds per frame on the sample (both subjects): the worker writing labels.npz,
    the computed annotations from the masks and from the video's labels.npz."""
    farm = work / "sample_farm"
    seq, split = "courtyard_pair_00", "test"
    n = sample.n_frames
    folder = farm / split / seq / f"{seq}_s1_f00000"
    (folder / "masks").mkdir(parents=True)
    for f in range(n):
        src = sample.dataset_root / "imageFiles" / seq / f"image_{f:05d}.jpg"
        os.link(src, folder / f"image_{f:05d}.jpg")
        mask = np.zeros((sample.height, sample.width), np.uint8)
        mask[sample.height // 2 :, :] = 255  # a blanket over the lower half
        cv2.imwrite(str(folder / "masks" / f"image_{f:05d}.png"), mask)
    _manifest(
        folder, split, seq, 0, list(range(n)), subject=1,
        dataset_root=sample.dataset_root, smpl_dir=sample.smpl_dir,
    )  # fmt: skip
    t = time.perf_counter()
    entry = entry_from_manifest(folder / MANIFEST, "")
    write_labels(folder, compute_video_labels(GroundTruthInputs(), entry))
    times = [(time.perf_counter() - t) / n]  # paid by the worker, once, at promotion
    for use in (False, True):
        t = time.perf_counter()
        export(
            farm,
            work / f"sample_export_{use}",
            ComputedSource(GroundTruthInputs(), use_label_files=use),
        )
        times.append((time.perf_counter() - t) / n)
    same = all(
        (work / "sample_export_True" / "json" / p.name).read_bytes() == p.read_bytes()
        for p in (work / "sample_export_False" / "json").glob("*.json")
    )
    if not same:
        raise SystemExit("computed export from labels.npz differs from the one from the masks")
    return times[0], times[1], times[2], n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--frames-per-video", type=int, default=100)
    ap.add_argument("--work", type=Path, default=None, help="Scratch folder (default: a temp dir).")
    args = ap.parse_args()
    fpv = args.frames_per_video
    n_videos = max(1, args.frames // fpv)
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_export_"))
    work.mkdir(parents=True, exist_ok=True)
    console = Console(width=150)
    try:
        console.print(f"setting up {n_videos} videos x {fpv} frames under {work} ...")
        sample = write_sample(work / "sample", n_frames=16, width=180, height=320)
        jpg = sample.dataset_root / "imageFiles" / "courtyard_pair_00" / "image_00000.jpg"
        png = work / "mask.png"
        mask = np.zeros((sample.height, sample.width), np.uint8)
        mask[sample.height // 2 :, :] = 255
        cv2.imwrite(str(png), mask)
        blanket = blanket_pixels(mask)
        farm = work / "farm"
        extra = max(1, n_videos // 100)
        videos = _sequences(n_videos + extra)
        # Hard links per file are limited (65,000 on ext4): spread them over copies.
        pool = work / "pool"
        pool.mkdir()
        jpgs, pngs = [], []
        for i in range(64):
            jpgs.append(pool / f"{i}.jpg")
            pngs.append(pool / f"{i}.png")
            shutil.copy(jpg, jpgs[-1])
            shutil.copy(png, pngs[-1])
        user = work / "3DPW_all_new.json"
        joints = _user_json(user, videos, fpv, sample.width, sample.height)
        for i, (split, seq, k) in enumerate(videos[:n_videos]):
            _video(farm, split, seq, k, fpv, jpgs[i % 64], pngs[i % 64], joints, blanket)
        out = work / "export"
        source = HybrikJsonSource([user], GroundTruthInputs())
        rows: list[tuple[str, object, float]] = []

        def timed(label: str, dest: Path = out, src: object = source, **kw: object) -> None:
            t = time.perf_counter()
            rep = export(farm, dest, src, options=ExportOptions(), **kw)  # type: ignore[arg-type]
            rows.append((label, rep, time.perf_counter() - t))

        old = HybrikJsonSource([user], GroundTruthInputs(), use_label_files=False)
        timed("first export, labels from the masks (old)", work / "export_old", old)
        timed("first export, labels from labels.npz")
        if (work / "export_old" / "json").is_dir():
            for p in (work / "export_old" / "json").glob("*.json"):
                if (out / "json" / p.name).read_bytes() != p.read_bytes():
                    raise SystemExit(f"{p.name}: the two first exports differ")
            shutil.rmtree(work / "export_old")
        timed("again, nothing changed")
        excl = work / "exclusions.json"
        gone = videos[: max(1, n_videos // 100)]
        write_exclusions(
            excl, {f"{s}/{q}_s0_f{k * fpv:05d}": Verdict("excluded", "bench") for s, q, k in gone}
        )
        timed(f"after excluding {len(gone)} videos", exclusions=JsonExclusions(excl))
        for i, (split, seq, k) in enumerate(videos[n_videos:]):
            _video(farm, split, seq, k, fpv, jpgs[i % 64], pngs[i % 64], joints, blanket)
        timed(f"after {extra} more videos", exclusions=JsonExclusions(excl))
        size = sum(p.stat().st_size for p in (out / "json").glob("*.json"))
        n_files = len(list((out / "json").glob("*.json")))
        shutil.rmtree(farm)
        shutil.rmtree(out)
        console.print("setting up the farm for the computed annotations ...")
        computed_farm = _computed_farm(work, videos[:n_videos], fpv, jpgs, pngs)
        computed = ComputedSource(GroundTruthInputs())
        for label in ("computed, first export, from labels.npz", "computed, again"):
            t = time.perf_counter()
            rep = export(computed_farm, work / "export_computed", computed)
            rows.append((label, rep, time.perf_counter() - t))
            if rep.label_sources["videos computed"]:
                raise SystemExit(f"smplx ran at export time: {dict(rep.label_sources)}")
        worker_labels, per_frame, per_frame_labels, n = _computed_per_frame(
            write_sample(work / "sample40", n_frames=40, width=180, height=320), work
        )

        table = Table(
            title=f"farm export, {n_videos} videos x {fpv} frames (2 CPU cores); "
            "annotations kept from a HybrIK JSON, then computed"
        )
        for col in (
            "phase",
            "written",
            "unchanged",
            "removed",
            "frames exported",
            "seconds",
            "frames/s",
        ):
            table.add_column(col, justify="right" if col != "phase" else "left")
        for label, rep, secs in rows:
            frames = rep.stats.total().exported.frames  # type: ignore[attr-defined]
            table.add_row(
                label, str(len(rep.written)), str(rep.unchanged), str(len(rep.removed)),  # type: ignore[attr-defined]
                str(frames), f"{secs:.2f}", f"{frames / secs:,.0f}",
            )  # fmt: skip
        console.print(table)
        t2 = Table(
            title=f"smplx + masks + silhouette coverage per frame, timed on a {n}-frame video "
            "of the two-person sample"
        )
        for col in ("where", "ms per frame", "100,000 frames at that rate"):
            t2.add_column(col, justify="right" if col != "where" else "left")
        for what, pf in (
            ("worker, writing labels.npz at promotion (once per video)", worker_labels),
            ("export of a video without labels.npz (not labelled by its worker)", per_frame),
        ):
            t2.add_row(what, f"{pf * 1000:.1f}", f"{pf * 100_000 / 60:.1f} min")
        console.print(t2)
        console.print(
            f"the same {n}-frame export with labels.npz: {per_frame_labels * 1000:.1f} ms per "
            "frame, mostly hashing the SMPL models once per export (measured at scale above: "
            "'computed, first export'); its JSON is byte-identical to the one without"
        )
        console.print(f"annotation JSON (HybrIK JSON mode): {size / 1e6:.0f} MB in {n_files} files")
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
