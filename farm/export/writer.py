"""Write the augmented dataset in the paper's layout, incrementally, with statistics.

:func:`export` runs four steps: :func:`_select` the videos (exclusions, failures, too
short), :func:`_build` their records (reusing the unchanged ones), :func:`_write_splits`
(drop the videos that left, splice each changed split's JSON, link ``imageFiles``) and
:func:`_finish` (statistics, index). The layout and what makes a re-export cheap:
ARCHITECTURE.md, "The export".
"""

from __future__ import annotations

import contextlib
import gc
import hashlib
import json
import os
import shutil
import time
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import orjson

from farm.contract import SPLITS
from farm.errors import DataError, SettingsError
from farm.export.builder import Build, Progress, build_all
from farm.export.coco_keypoints import CATEGORY
from farm.export.exclusions import ExclusionSource, NoExclusions, Verdict
from farm.export.layout import (
    IMAGE_ROOT,
    INDEX_FILE,
    SOURCE_MIRROR,
    STATS_FILE,
    annotation_file,
    coco_keypoints_file,
    hybrik_cache,
    keypoint_records_path,
    records_path,
)
from farm.export.occlusion_stats import JointOcclusion
from farm.export.options import ExportOptions
from farm.export.records_cache import copy_range, fragment_ranges
from farm.export.sources import AnnotationSource
from farm.export.stats import DatasetStats
from farm.settings import FarmSettings
from farm.storage.atomic import atomic_write, temporary_name
from farm.storage.finished_videos import VideoEntry, discover
from farm.storage.layout import video_dir
from farm.storage.roots import OutputRoot, open_root

INDEX_FORMAT = "blanketgen-export-index"
_CATEGORIES = b'[{"id":1,"name":"person","supercategory":"person"}]'
_INFO = b'{"description":"BlanketGen-3DPW: 3DPW with simulated blanket occlusions","version":"1.0"}'
_KEYPOINT_CATEGORIES = orjson.dumps([CATEGORY])

SkipCategory = Literal["excluded", "failed", "gt_suspect", "too_short", "incomplete", "unreadable"]


@dataclass(frozen=True)
class Skipped:
    """A video (or failed job) left out of the export, and why."""

    key: str
    split: str
    frames: int
    category: SkipCategory
    reason: str
    note: str = ""


@dataclass
class ExportReport:
    """What one export did: what ``farm export`` prints and the tests check."""

    out: Path
    stats: DatasetStats
    skipped: list[Skipped] = field(default_factory=list)
    written: list[str] = field(default_factory=list)
    unchanged: int = 0
    removed: list[str] = field(default_factory=list)
    splits_written: list[str] = field(default_factory=list)
    frames_without_annotation: int = 0
    #: Where the written videos' labels came from (labels.npz, computed, masks), counted.
    label_sources: Counter = field(default_factory=Counter)
    #: Videos a worker process handed back to the main one because they needed smplx.
    handed_back: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def exported_videos(self) -> int:
        return self.stats.total().exported.videos


class _Index:
    """``export_index.json``: slots, digests and cached manifest entries."""

    def __init__(self, path: Path):
        self.path = path
        self.slots: dict[str, int] = {}
        self.next_slot = 1
        self.videos: dict[str, dict] = {}
        self.splits: dict[str, dict] = {}
        self.manifests: dict[str, VideoEntry] = {}
        if path.is_file():
            try:
                doc = json.loads(path.read_text())
            except json.JSONDecodeError as exc:
                raise DataError(path, None, "the export's index (JSON)", str(exc)) from None
            if doc.get("format") != INDEX_FORMAT:
                raise DataError(path, "format", repr(INDEX_FORMAT), repr(doc.get("format")))
            self.slots = {k: int(v) for k, v in doc.get("slots", {}).items()}
            self.next_slot = int(doc.get("next_slot", max(self.slots.values(), default=0) + 1))
            self.videos = doc.get("videos", {})
            self.splits = doc.get("splits", {})
            for e in doc.get("manifests", []):
                entry = VideoEntry.from_cache(e)
                if entry is not None:  # else its manifest is read again
                    self.manifests[entry.manifest_sha256] = entry

    def slot(self, key: str) -> int:
        if key not in self.slots:
            self.slots[key] = self.next_slot
            self.next_slot += 1
        return self.slots[key]

    def save(self, farm_out: Path, entries: list[VideoEntry]) -> None:
        doc = {
            "format": INDEX_FORMAT,
            "version": 1,
            "farm_out": str(farm_out),
            "next_slot": self.next_slot,
            "slots": self.slots,
            "videos": self.videos,
            "splits": self.splits,
            "manifests": [e.to_json() for e in entries],
        }
        atomic_write(self.path, orjson.dumps(doc))


def _write_split(out: Path, split: str, keys: list[str]) -> Path:
    """Splice the cached per-video records into one COCO file: every video's images,
    then every video's annotations, copied from the records files in the kernel."""
    path = _splice(annotation_file(out, split), [records_path(out, k) for k in keys], _CATEGORIES)
    hybrik_cache(path).unlink(missing_ok=True)  # HybrIK's parsed cache is now stale
    return path


def _write_keypoints(out: Path, split: str, keys: list[str]) -> Path:
    """The split's COCO keypoints file (``--coco-keypoints``), spliced the same way."""
    paths = [keypoint_records_path(out, k) for k in keys]
    return _splice(coco_keypoints_file(out, split), paths, _KEYPOINT_CATEGORIES)


def _splice(path: Path, records: list[Path], categories: bytes) -> Path:
    """Write ``path`` from the records files ``records`` (:func:`_write_split`)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path)
    ranges = [(r, *fragment_ranges(r)) for r in records]
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        os.write(fd, b'{"info":' + _INFO + b',"categories":' + categories + b',"images":[')
        for part in (1, 2):
            first = True
            for rec in ranges:
                if rec[part][1] == 0:
                    continue  # an empty array
                if not first:
                    os.write(fd, b",")
                copy_range(rec[0], fd, rec[part])
                first = False
            os.write(fd, b'],"annotations":[' if part == 1 else b"]}")
    finally:
        os.close(fd)
    tmp.replace(path)
    return path


def _records_intact(out: Path, key: str, options: ExportOptions) -> bool:
    """The video's cached records (and keypoint records, when asked for) are there and
    whole (else the video is rebuilt)."""
    paths = [records_path(out, key)]
    if options.coco_keypoints:
        paths.append(keypoint_records_path(out, key))
    try:
        for path in paths:
            fragment_ranges(path)
    except (DataError, OSError):
        return False
    return True


def _joint_occlusion(out: Path, key: str, info: dict) -> JointOcclusion:
    """A kept video's occlusion counts: from the index, else (an index written before
    it kept them) from its records file, once: the index keeps them from now on."""
    if "joint_occlusion" not in info:
        path = records_path(out, key)
        _, (offset, length) = fragment_ranges(path)
        with path.open("rb") as fh:
            fh.seek(offset)
            annotations = orjson.loads(b"[" + fh.read(length) + b"]")
        info["joint_occlusion"] = JointOcclusion.from_annotations(annotations).to_info()
    return JointOcclusion.from_info(info["joint_occlusion"])


def _remove_video(out: Path, key: str, info: dict) -> None:
    folder = out / info["dir"]
    if folder.is_dir():
        shutil.rmtree(folder)
    records_path(out, key).unlink(missing_ok=True)
    keypoint_records_path(out, key).unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        folder.parent.rmdir()  # the sequence folder, once empty


def _sync_image_links(out: Path, sequences: dict[str, str]) -> None:
    """``imageFiles/<sequence>`` -> ``../<split>/<sequence>`` for exported sequences."""
    root = out / IMAGE_ROOT
    root.mkdir(exist_ok=True)
    for link in root.iterdir():
        if link.is_symlink() and link.name not in sequences:
            link.unlink()
    for seq, split in sequences.items():
        link = root / seq
        target = Path("..") / split / seq
        if link.is_symlink() and Path(os.readlink(link)) == target:
            continue
        if link.is_symlink() or link.is_file():
            link.unlink()
        elif link.exists():
            raise SettingsError(f"{link} exists and is not a link made by the export")
        link.symlink_to(target, target_is_directory=True)


def _check_roots(farm_out: Path, out: Path) -> None:
    fo, o = farm_out.resolve(), out.resolve()
    if not fo.is_dir():
        raise SettingsError(f"the farm's output root {farm_out} is not a directory")
    if fo == o:
        raise SettingsError("--out must differ from the farm's output root")
    if any(o.is_relative_to(fo / s) for s in SPLITS):
        raise SettingsError(f"--out {out} lies inside the farm's split folders")


@contextlib.contextmanager
def _gc_paused() -> Iterator[None]:
    """Pause the cyclic garbage collector. An export holds millions of small acyclic
    objects (the user's annotations, the records): every full collection walks them
    all, which made a 100,000-frame export a third slower; reference counting still
    frees everything."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


# --- the steps of an export ----------------------------------------------------------


def _open_farm_out(root: OutputRoot, farm_out: Path | str, out: Path) -> Path:
    """The local folder the farm's videos are read from (made ready), and ``out`` made.

    A local root is used in place, once checked not to overlap ``out``; an object
    store's complete videos are mirrored under ``out`` first."""
    if root.is_local:
        local = Path(farm_out).resolve()
        _check_roots(local, out)
        out.mkdir(parents=True, exist_ok=True)
        return local
    out.mkdir(parents=True, exist_ok=True)
    return root.mirror(out / SOURCE_MIRROR)


def _record_skip(report: ExportReport, skip: Skipped) -> None:
    """List a video left out and count its frames where the paper counts them: the
    excluded by reason, the others by category."""
    st = report.stats.splits[skip.split]
    if skip.category == "excluded":
        st.excluded.add(skip.frames)
        st.excluded_by_reason[skip.reason].add(skip.frames)
    else:
        st.skipped[skip.category].add(skip.frames)
    report.skipped.append(skip)


def _why_skipped(e: VideoEntry, verdict: Verdict | None, options: ExportOptions) -> Skipped | None:
    """Why a finished video stays out of the export, or None when it goes in. An
    exclusion wins over a failure, which wins over a ground-truth suspect left out on
    request (``exclude_suspects``; never by default), which wins over being too short."""
    n = len(e.frames)
    min_frames = options.min_frames
    if verdict is not None and verdict.state == "excluded":
        return Skipped(e.key, e.split, n, "excluded", verdict.reason, verdict.note)
    if not e.ok or (verdict is not None and verdict.state == "failed"):
        reason = verdict.reason if verdict else (e.failure_class or e.stop_reason)
        return Skipped(e.key, e.split, n, "failed", reason, e.message)
    if options.exclude_suspects and e.gt_suspect:
        reason = f"gt_suspect: {e.gt_reason}" if e.gt_reason else "gt_suspect"
        return Skipped(e.key, e.split, n, "gt_suspect", reason)
    if n < min_frames:
        return Skipped(e.key, e.split, n, "too_short", f"{n} < {min_frames} frames")
    return None


def _select(
    farm_out: Path,
    entries: list[VideoEntry],
    unreadable: list[tuple[Path, str]],
    verdicts: dict[str, Verdict],
    options: ExportOptions,
    report: ExportReport,
) -> list[VideoEntry]:
    """Step 1: the videos to export. Every finished video counts as generated (and as
    checked / suspect by its ground-truth check); the unreadable, excluded, failed,
    suspect (``exclude_suspects`` only) and too short ones are reported and counted, and
    so are the ledger's failed jobs that left no video."""
    stats = report.stats
    for path, why in unreadable:
        split = path.parent.parent.parent.name
        report.skipped.append(
            Skipped(str(path.parent.relative_to(farm_out)), split, 0, "unreadable", why)
        )

    exportable: list[VideoEntry] = []
    seen: set[str] = set()
    for e in entries:
        seen.add(e.key)
        st = stats.splits[e.split]
        st.generated.add(len(e.frames))
        if e.gt_checked:
            st.gt_checked.add(len(e.frames))
        if e.gt_suspect:
            st.gt_suspect.add(len(e.frames))
        skip = _why_skipped(e, verdicts.get(e.key), options)
        if skip is None:
            exportable.append(e)
        else:
            _record_skip(report, skip)

    for key, verdict in verdicts.items():
        split = key.split("/", 1)[0]
        if key in seen or split not in stats.splits:
            continue
        if verdict.state == "failed":
            stats.splits[split].failed_jobs += 1
            report.skipped.append(Skipped(key, split, 0, "failed", verdict.reason, verdict.note))
    return exportable


def _video_digest(e: VideoEntry, source: AnnotationSource, options: ExportOptions) -> str:
    """What a video's export depends on: its manifest, its annotation source's inputs
    and the options that change its output. Raises :class:`DataError` when the source
    lacks the video's inputs."""
    return hashlib.sha256(
        f"{e.manifest_sha256}|{source.digest(e)}|{options.key()}".encode()
    ).hexdigest()[:24]


def _plan_builds(
    out: Path,
    exportable: list[VideoEntry],
    source: AnnotationSource,
    options: ExportOptions,
    index: _Index,
    report: ExportReport,
) -> tuple[dict[str, dict], list[Build]]:
    """The index entries of the videos kept as they are (same digest, folder and
    records intact) and the builds of the others."""
    keep: dict[str, dict] = {}
    builds: list[Build] = []
    for e in exportable:
        key = e.key
        try:
            digest = _video_digest(e, source, options)
        except DataError as exc:
            _record_skip(report, Skipped(key, e.split, len(e.frames), "incomplete", str(exc)))
            continue
        old = index.videos.get(key)
        rel_dir = video_dir(Path(), e.split, e.sequence, e.video).as_posix()
        if (
            old is not None
            and old.get("digest") == digest
            and (out / rel_dir).is_dir()
            and _records_intact(out, key, options)
        ):
            keep[key] = old
            report.unchanged += 1
        else:
            old_dir = old["dir"] if old is not None else None
            builds.append(Build(e, index.slot(key), digest, rel_dir, old_dir))
    return keep, builds


def _build(
    out: Path,
    exportable: list[VideoEntry],
    source: AnnotationSource,
    options: ExportOptions,
    index: _Index,
    report: ExportReport,
    progress: Progress | None = None,
) -> dict[str, dict]:
    """Step 2: every exported video's records, built where its digest changed and
    reused otherwise; returns the index entries of the videos now in the export and
    counts their frames and annotations. ``progress(done, total)`` follows the builds."""
    keep, builds = _plan_builds(out, exportable, source, options, index, report)
    by_key = {e.key: e for e in exportable}
    for done in build_all(out, source, options, builds, progress):
        e = by_key[done.key]
        report.label_sources.update(done.label_sources)
        if done.handed_back:
            report.handed_back.append(done.key)
        if done.info is None:
            reason = done.skipped or "not built"
            _record_skip(report, Skipped(done.key, e.split, len(e.frames), "incomplete", reason))
            continue
        keep[done.key] = done.info
        report.written.append(done.key)

    for e in exportable:
        info = keep.get(e.key)
        if info is None:
            continue
        st = report.stats.splits[e.split]
        st.exported.add(info["frames"])
        st.annotations += info["annotations"]
        st.occluded_annotations += info["occluded"]
        st.occlusion.add(_joint_occlusion(out, e.key, info))
        if e.gt_suspect:
            st.gt_suspect_exported.add(info["frames"])
        report.frames_without_annotation += info.get("frames_without_annotation", 0)
    return keep


def _splits_to_write(
    out: Path, keep: dict[str, dict], index: _Index, report: ExportReport
) -> dict[str, list[str]]:
    """The splits whose JSON must be rewritten (their set of video digests changed, or
    the file is gone), with their videos. A split left without videos loses its file."""
    to_write: dict[str, list[str]] = {}
    for split in SPLITS:
        keys = sorted(k for k, v in keep.items() if v["split"] == split)
        digest = hashlib.sha256(
            "|".join(f"{k}:{keep[k]['digest']}" for k in keys).encode()
        ).hexdigest()
        path = annotation_file(out, split)
        if not keys:
            if path.exists():
                path.unlink()
                hybrik_cache(path).unlink(missing_ok=True)
                report.splits_written.append(split)
            index.splits.pop(split, None)
            continue
        if index.splits.get(split, {}).get("digest") != digest or not path.is_file():
            to_write[split] = keys
            report.splits_written.append(split)
        index.splits[split] = {"digest": digest, "file": path.relative_to(out).as_posix()}
    return to_write


def _sequence_splits(farm_out: Path, keep: dict[str, dict]) -> dict[str, str]:
    """Each exported sequence's split; one sequence in two splits is refused, since
    HybrIK opens ``imageFiles/<sequence>/...`` whatever the split."""
    seq_split: dict[str, str] = {}
    for v in keep.values():
        other = seq_split.setdefault(v["sequence"], v["split"])
        if other != v["split"]:
            raise DataError(
                farm_out,
                v["sequence"],
                "each sequence in one split (HybrIK opens imageFiles/<sequence>/...)",
                f"{other} and {v['split']}",
            )
    return seq_split


def _keypoint_files_to_write(
    out: Path, keep: dict[str, dict], to_write: dict[str, list[str]], options: ExportOptions
) -> dict[str, list[str]]:
    """The splits whose COCO keypoints file must be (re)written: with
    ``coco_keypoints``, those whose annotations are rewritten or whose keypoints file
    is gone. Without, and for a split without videos, a keypoints file left by an
    earlier export is removed: it would describe other videos."""
    files: dict[str, list[str]] = {}
    for split in SPLITS:
        path = coco_keypoints_file(out, split)
        keys = sorted(k for k, v in keep.items() if v["split"] == split)
        if not options.coco_keypoints or not keys:
            path.unlink(missing_ok=True)
        elif split in to_write or not path.is_file():
            files[split] = keys
    return files


def _write_splits(
    farm_out: Path,
    out: Path,
    keep: dict[str, dict],
    index: _Index,
    report: ExportReport,
    options: ExportOptions,
) -> None:
    """Step 3: remove the videos that left the export, write the per-split JSON that
    changed (and the COCO keypoints, when asked for) and link every exported sequence
    under ``imageFiles``."""
    for key, info in index.videos.items():
        if key not in keep:
            _remove_video(out, key, info)
            report.removed.append(key)
    index.videos = keep

    to_write = _splits_to_write(out, keep, index, report)
    keypoints = _keypoint_files_to_write(out, keep, to_write, options)
    tasks = [(_write_split, s, k) for s, k in to_write.items()]
    tasks += [(_write_keypoints, s, k) for s, k in keypoints.items()]
    # One thread per file: the work is reading and writing files, which frees the GIL.
    with ThreadPoolExecutor(max_workers=max(1, len(tasks))) as pool:
        for done in [pool.submit(write, out, s, k) for write, s, k in tasks]:
            done.result()

    _sync_image_links(out, _sequence_splits(farm_out, keep))


def _finish(
    out: Path,
    report: ExportReport,
    about: dict[str, object],
    index: _Index,
    farm_out: Path,
    entries: list[VideoEntry],
) -> None:
    """Step 4: ``stats.json`` (the counts, ``about`` the export, what was skipped),
    then the index, last: until it is saved, the next export starts from the previous one."""
    atomic_write(
        out / STATS_FILE,
        orjson.dumps(
            {
                **report.stats.to_dict(),
                **about,
                "exported_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "skipped": [s.__dict__ for s in report.skipped],
            },
            option=orjson.OPT_INDENT_2,
        ),
    )
    index.save(farm_out, entries)


@_gc_paused()
def export(
    farm_out: Path | str,
    out: Path,
    source: AnnotationSource,
    *,
    exclusions: ExclusionSource | None = None,
    options: ExportOptions | None = None,
    storage_settings: FarmSettings | None = None,
    progress: Progress | None = None,
) -> ExportReport:
    """Export the farm's finished videos under ``out`` (module doc); returns what it did.

    ``farm_out`` is the farm's output root: a path, or an object-store URL whose
    complete videos (those with a manifest) are first mirrored under
    ``out/.export/source`` (only the ones whose manifest changed), endpoint and
    credentials from ``storage_settings`` (default: the ``FARM_*`` environment).
    ``progress(done, total)`` is told how many of the videos to build are built
    (``farm export``'s progress bar), from ``(0, total)`` on.
    """
    started = time.perf_counter()
    options = options or ExportOptions()
    exclusions = exclusions or NoExclusions()
    out = Path(out).resolve()
    shown = str(farm_out)
    root = open_root(farm_out, storage_settings)
    local = _open_farm_out(root, farm_out, out)
    index = _Index(out / INDEX_FILE)
    verdicts = exclusions.verdicts()
    entries, unreadable = discover(local, index.manifests)
    if options.run is not None:
        entries = [e for e in entries if e.run == options.run]
    report = ExportReport(out=out, stats=DatasetStats())

    exportable = _select(local, entries, unreadable, verdicts, options, report)
    keep = _build(out, exportable, source, options, index, report, progress)
    _write_splits(local, out, keep, index, report, options)
    report.seconds = time.perf_counter() - started
    about = {
        "annotation_source": source.description,
        "exclusions": exclusions.description,
        "min_frames": options.min_frames,
        "exclude_suspects": options.exclude_suspects,
        "coco_keypoints": options.coco_keypoints,
        "run": options.run,
        "farm_out": str(local) if root.is_local else shown,
    }
    _finish(out, report, about, index, local, entries)
    return report
