"""Build the videos an export has to (re)write, in parallel worker processes.

Each video is hard-linked into a temporary folder, given its COCO records and swapped
into place. Videos are independent, so they spread over forked processes, one per
core; the few that need smplx are built afterwards by spawned ones (torch's thread
pools do not survive a fork). :func:`build_all` reports ``progress(done, total)``.
"""

from __future__ import annotations

import multiprocessing
import os
import re
import shutil
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from farm.errors import DataError
from farm.export.coco_keypoints import video_keypoints
from farm.export.layout import keypoint_records_path, records_path
from farm.export.occlusion_stats import JointOcclusion
from farm.export.options import ExportOptions
from farm.export.records_cache import write_records
from farm.export.sources import AnnotationSource
from farm.labels import ground_truth as dataset_mod
from farm.storage.finished_videos import VideoEntry
from farm.storage.layout import MANIFEST

#: ``progress(done, total)``: videos built so far, of the videos to build.
Progress = Callable[[int, int], None]

_SAFE_REL = re.compile(r"^[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*$")
#: Below this many videos per worker the pool costs more than it saves.
_MIN_VIDEOS_PER_WORKER = 4


@dataclass(frozen=True)
class Build:
    """One video to (re)build."""

    entry: VideoEntry
    slot: int
    digest: str
    rel_dir: str  # its folder under the export root
    old_dir: str | None  # the folder of its previous export, replaced when this one is done


@dataclass
class Built:
    """What became of one :class:`Build`: its index entry, or why it was skipped."""

    key: str
    info: dict | None = None
    skipped: str | None = None
    needs_bodies: bool = False
    #: A worker process handed it back (it needed smplx) and the parent built it.
    handed_back: bool = False
    label_sources: Counter = field(default_factory=Counter)


def safe_rel(manifest: Path, rel: str) -> str:
    """A file name from a manifest, refused unless it stays inside the video folder."""
    if not _SAFE_REL.match(rel) or ".." in rel.split("/"):
        expected = "relative file names inside the video folder"
        raise DataError(manifest, "frames", expected, repr(rel))
    return rel


def place(src: str, dst: str, link: str) -> str:
    """Hard link ``src`` at ``dst`` (copy across filesystems or when asked)."""
    if link == "hardlink":
        try:
            os.link(src, dst)
            return "link"
        except FileNotFoundError:
            raise
        except OSError:
            pass
    shutil.copy2(src, dst)
    return "copy"


def stage_video(out: Path, build: Build, options: ExportOptions) -> tuple[Path, str | None]:
    """Place a video's frames (and masks) in a temporary folder next to their final
    place: (folder, None), or (folder, why) when a file is missing. The masks are
    checked even when they are not exported: the occlusion labels may need them."""
    entry = build.entry
    final = out / build.rel_dir
    tmp = final.with_name(f".{final.name}.export-tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    manifest = entry.path / MANIFEST
    rels = [safe_rel(manifest, rel) for rel in (*entry.images, *entry.masks)]
    src_root, dst_root = entry.folder, str(tmp)
    os.makedirs(dst_root)
    for parent in sorted({os.path.dirname(rel) for rel in rels} - {""}):
        os.makedirs(f"{dst_root}/{parent}", exist_ok=True)
    placed = list(entry.images) + (list(entry.masks) if options.masks else [])
    for rel in placed:  # the names are checked: plain concatenation is a safe join
        try:
            place(f"{src_root}/{rel}", f"{dst_root}/{rel}", options.link)
        except FileNotFoundError:
            return tmp, f"{rel} missing"
    if not options.masks:
        for rel in entry.masks:
            if not os.path.isfile(f"{src_root}/{rel}"):
                return tmp, f"{rel} missing"
    return tmp, None


def build_video(out: Path, source: AnnotationSource, options: ExportOptions, build: Build) -> Built:
    """Build one video (module doc); a DataError skips it with its message."""
    entry = build.entry
    done = Built(entry.key)
    staged: Path | None = None
    try:
        staged, missing = stage_video(out, build, options)
        if missing is not None:
            done.skipped = missing
            return done
        records = source.records(entry, build.slot)
        keypoints = None
        if options.coco_keypoints:
            keypoints = video_keypoints(source.dataset, entry, build.slot, build.rel_dir)
    except DataError as exc:
        done.skipped = str(exc)
        return done
    except dataset_mod.BodiesNotHere:
        done.needs_bodies = True
        return done
    finally:
        if staged is not None and (done.skipped or done.needs_bodies):
            shutil.rmtree(staged, ignore_errors=True)
    if build.old_dir is not None and (out / build.old_dir).is_dir():
        shutil.rmtree(out / build.old_dir)
    final = out / build.rel_dir
    if final.exists():
        shutil.rmtree(final)
    staged.rename(final)
    write_records(records_path(out, entry.key), records)
    if keypoints is not None:
        write_records(keypoint_records_path(out, entry.key), keypoints)
    else:
        keypoint_records_path(out, entry.key).unlink(missing_ok=True)
    done.label_sources.update(records.label_sources)
    done.info = {
        "digest": build.digest,
        "split": entry.split,
        "sequence": entry.sequence,
        "video": entry.video,
        "dir": build.rel_dir,
        "frames": len(entry.frames),
        "images": len(records.images),
        "annotations": len(records.annotations),
        "occluded": sum(1 for a in records.annotations if a.get("occluded")),
        "frames_without_annotation": records.frames_without_annotation,
        "joint_occlusion": JointOcclusion.from_annotations(records.annotations).to_info(),
    }
    return done


#: The work of a forked pool, set in the parent just before it forks (inherited).
_POOL_WORK: tuple[Path, AnnotationSource, ExportOptions, list[Build]] | None = None
#: The work of a spawned pool's process, sent once when it starts.
_SPAWNED_WORK: tuple[Path, AnnotationSource, ExportOptions] | None = None


def _forked_init() -> None:
    dataset_mod.forbid_bodies()


def _build_nth(i: int) -> Built:
    assert _POOL_WORK is not None
    out, source, options, builds = _POOL_WORK
    return build_video(out, source, options, builds[i])


def _spawned_init(out: Path, source: AnnotationSource, options: ExportOptions) -> None:
    global _SPAWNED_WORK
    import torch  # one thread each: the pool already has a process per core

    torch.set_num_threads(1)
    _SPAWNED_WORK = (out, source, options)


def _build_spawned(build: Build) -> Built:
    assert _SPAWNED_WORK is not None
    out, source, options = _SPAWNED_WORK
    done = build_video(out, source, options, build)
    done.handed_back = True
    return done


def worker_count(options: ExportOptions, n_builds: int) -> int:
    """``options.jobs`` (at most one per video), else one per CPU core, fewer when the
    videos are too few to pay for the processes."""
    if options.jobs is not None:
        return max(1, min(options.jobs, n_builds))
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, n_builds // _MIN_VIDEOS_PER_WORKER))


class _Counter:
    """Counts finished videos for a :data:`Progress` (nothing without one)."""

    def __init__(self, progress: Progress | None, total: int) -> None:
        self.progress, self.total, self.done = progress, total, 0
        if progress is not None:
            progress(0, total)

    def counted(self, built: Iterable[Built]) -> Iterator[Built]:
        """``built`` as it comes, each one counted unless it goes back for smplx."""
        for b in built:
            if not b.needs_bodies:
                self.done += 1
                if self.progress is not None:
                    self.progress(self.done, self.total)
            yield b


def _build_with_bodies(
    out: Path,
    source: AnnotationSource,
    options: ExportOptions,
    builds: list[Build],
    jobs: int,
    counter: _Counter,
) -> list[Built]:
    """Build videos that need smplx: in spawned processes (fresh interpreters, where
    torch is safe; each loads the source again: the user's JSON, the models) when
    there are several, else here."""
    jobs = min(jobs, len(builds))
    if jobs <= 1:
        done = list(counter.counted(build_video(out, source, options, b) for b in builds))
        for d in done:
            d.handed_back = True
        return done
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(jobs, initializer=_spawned_init, initargs=(out, source, options)) as pool:
        return list(counter.counted(pool.imap(_build_spawned, builds, chunksize=1)))


def build_all(
    out: Path,
    source: AnnotationSource,
    options: ExportOptions,
    builds: list[Build],
    progress: Progress | None = None,
) -> list[Built]:
    """Build every video of ``builds``; results in the order of ``builds``.
    ``progress(done, total)`` is told as each video is finished."""
    global _POOL_WORK
    counter = _Counter(progress, len(builds))
    jobs = worker_count(options, len(builds))
    if jobs <= 1 or "fork" not in multiprocessing.get_all_start_methods():
        return list(counter.counted(build_video(out, source, options, b) for b in builds))
    source.prepare()  # parse the user's JSON once, before the fork
    _POOL_WORK = (out, source, options, builds)
    try:
        ctx = multiprocessing.get_context("fork")
        chunk = max(1, min(8, len(builds) // (jobs * 8)))
        with ctx.Pool(jobs, initializer=_forked_init) as pool:
            # imap, not map: the results in order, each as soon as it is there
            results = list(
                counter.counted(pool.imap(_build_nth, range(len(builds)), chunksize=chunk))
            )
    finally:
        _POOL_WORK = None
    back = [i for i, r in enumerate(results) if r.needs_bodies]
    if back:
        redone = _build_with_bodies(out, source, options, [builds[i] for i in back], jobs, counter)
        for i, r in zip(back, redone, strict=True):
            results[i] = r
    return results
