"""The farm's finished videos, found from their manifests alone.

Every promoted video folder holds a ``meta.json`` (:mod:`farm.storage.layout`) with its
job spec, its result and its frames; the exporter needs nothing else to know what
exists. A manifest is read (and validated by pydantic) only when its bytes changed
since the last export: the export index keeps each video's entry by the manifest's
sha256, so a re-export of a large root reads a few kilobytes per video.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, fields
from pathlib import Path

from farm.contract import SPLITS, StopReason
from farm.errors import DataError
from farm.storage.layout import MANIFEST, read_manifest
from farm.storage.run_roots import read_run_roots


@dataclass(frozen=True)
class VideoFolder:
    """A video's folder and what its labels are computed from: which frames of which
    sequence, where its masks are (relative to the folder) and its run's roots. A video
    in its staging folder (the worker labels it right after compositing) is one; a
    finished video found by its manifest is a :class:`VideoEntry`."""

    split: str
    sequence: str
    video: str
    folder: str  # absolute path of the video's folder
    frames: tuple[int, ...]
    masks: tuple[str, ...]
    dataset_root: str
    smpl_dir: str

    @property
    def key(self) -> str:
        return f"{self.split}/{self.video}"

    @property
    def path(self) -> Path:
        return Path(self.folder)


@dataclass(frozen=True)
class VideoEntry(VideoFolder):
    """What the export needs to know about one video folder of the farm output."""

    subject: int
    start_frame: int
    run: str
    manifest_sha256: str
    images: tuple[str, ...]  # relative to the folder
    ok: bool
    stop_reason: str
    failure_class: str | None
    message: str
    #: The ground-truth check's verdict (``result.ground_truth`` of the manifest): the
    #: export counts the flagged videos and leaves them out when asked
    #: (``--exclude-suspects``). Videos made before the check have none (checked False).
    gt_checked: bool = False
    gt_suspect: bool = False
    gt_reason: str = ""

    def to_json(self) -> dict:
        # Not dataclasses.asdict: it deep-copies every tuple, a second per 1,000 videos.
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["frames"] = list(self.frames)
        d["images"] = list(self.images)
        d["masks"] = list(self.masks)
        return d

    @classmethod
    def from_json(cls, d: dict) -> VideoEntry:
        return cls(
            **{
                **d,
                "frames": tuple(d["frames"]),
                "images": tuple(d["images"]),
                "masks": tuple(d["masks"]),
            }
        )

    @classmethod
    def from_cache(cls, d: dict) -> VideoEntry | None:
        """An entry cached by an earlier export, or None when it was written with other
        fields (an older or newer farm): its manifest is then read again. Filling the
        missing fields with their defaults instead would pass an unchanged manifest's
        stale entry on, e.g. a suspect video cached before the ground-truth check's
        fields existed would count as unchecked for good."""
        if set(d) != _ENTRY_FIELDS:
            return None
        try:
            return cls.from_json(d)
        except (KeyError, TypeError):
            return None


_ENTRY_FIELDS = frozenset(f.name for f in fields(VideoEntry))


def manifest_paths(farm_out: Path) -> list[Path]:
    """Every ``<split>/<sequence>/<video>/meta.json`` under a farm output root, sorted."""
    root = Path(farm_out)
    found: list[Path] = []
    for split in SPLITS:
        if (root / split).is_dir():
            found += sorted((root / split).glob(f"*/*/{MANIFEST}"))
    return found


def entry_from_manifest(path: Path, digest: str) -> VideoEntry:
    """Read one manifest into a :class:`VideoEntry`; its folder must match its content."""
    m = read_manifest(path)
    folder = path.parent
    rel = (folder.parent.parent.name, folder.parent.name, folder.name)
    if rel != (m.split, m.sequence, m.video):
        raise DataError(
            path,
            "video",
            f"a manifest in its own folder {'/'.join(rel)}",
            f"{m.split}/{m.sequence}/{m.video}",
        )
    frames = tuple(f.frame for f in m.frames)
    gt = m.result.ground_truth
    roots = read_run_roots(folder.parents[2], m.spec.run)  # <root>/<split>/<seq>/<video>
    if list(frames) != list(m.result.frames_written):
        raise DataError(
            path, "frames", "one entry per frame in result.frames_written", f"{len(frames)}"
        )
    return VideoEntry(
        split=m.split,
        sequence=m.sequence,
        video=m.video,
        subject=m.subject,
        start_frame=m.spec.start_frame,
        run=m.spec.run,
        folder=str(folder.resolve()),
        manifest_sha256=digest,
        frames=frames,
        images=tuple(f.image for f in m.frames),
        masks=tuple(f.mask for f in m.frames),
        dataset_root=roots.dataset_root if roots else "",
        smpl_dir=roots.smpl_dir if roots else "",
        ok=m.result.stop_reason is not StopReason.ERROR,
        stop_reason=str(m.result.stop_reason),
        failure_class=str(m.result.failure_class) if m.result.failure_class else None,
        message=m.result.message,
        gt_checked=gt is not None,
        gt_suspect=gt is not None and gt.suspect,
        gt_reason=gt.reason if gt is not None else "",
    )


def discover(
    farm_out: Path, known: dict[str, VideoEntry] | None = None
) -> tuple[list[VideoEntry], list[tuple[Path, str]]]:
    """All videos under ``farm_out``: (entries, unreadable manifests with the error).

    ``known`` maps a manifest's sha256 to an entry read earlier: unchanged manifests
    are not parsed again.
    """
    known = known or {}
    entries: list[VideoEntry] = []
    bad: list[tuple[Path, str]] = []
    for path in manifest_paths(farm_out):
        try:
            data = path.read_bytes()
        except OSError as exc:
            bad.append((path, str(exc)))
            continue
        digest = hashlib.sha256(data).hexdigest()
        entry = known.get(digest)
        if entry is not None and entry.folder == str(path.parent.resolve()):
            entries.append(entry)
            continue
        try:
            entries.append(entry_from_manifest(path, digest))
        except DataError as exc:
            bad.append((path, str(exc)))
    return entries, bad
