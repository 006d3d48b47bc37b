"""Where a finished video lives, and how it gets there without ever being half there.

Layout (paper, section Format; design.md)::

    <out>/<split>/<sequence>/<video>/image_XXXXX.jpg   source frame numbers
    <out>/<split>/<sequence>/<video>/masks/image_XXXXX.png   blanket alpha per frame
    <out>/<split>/<sequence>/<video>/labels.npz        per-frame ground truth (farm.labels)
    <out>/<split>/<sequence>/<video>/meta.json         spec, result, settings, versions, checksums
    <out>/<split>/<sequence>/<video>/preview.jpg       contact sheet for review

A video is written under ``<out>/.staging/<run>/<video>.<attempt>.<token>`` (one folder
per run and attempt, so runs sharing an output root and attempts of one job never touch
each other's) and promoted with one ``os.rename`` of the directory, atomic on one
filesystem, so a reader sees either no video or all of it. Promotion never replaces a
video that is already there: the first complete attempt wins, and only a complete one
is promoted (:func:`check_complete`: every frame the render says it wrote, present
with the checksum its manifest records).
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from farm.contract import SPLITS, JobResult, JobSpec
from farm.errors import DataError, StorageError

MANIFEST = "meta.json"
STAGING = ".staging"
_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,128}$")


def _check_name(kind: str, value: str) -> str:
    """Folder names come from data: refuse anything that could leave the output root."""
    if not _NAME.match(value) or value in {".", ".."}:
        raise ValueError(f"{kind} {value!r} is not a safe folder name ([A-Za-z0-9_.-]{{1,128}})")
    return value


def video_dir(out: Path, split: str, sequence: str, video: str) -> Path:
    """The final folder of one video."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    return Path(out) / split / _check_name("sequence", sequence) / _check_name("video", video)


def staging_dir(out: Path, video: str, token: str, *, run: str | None = None) -> Path:
    """The per-attempt folder a video is written into before promotion: under the run's
    own folder when there is a run (a farm job), so that a run removing what its own
    dead attempts left behind can never reach another run's staging folders."""
    base = Path(out) / STAGING
    if run is not None:
        base = base / _check_name("run", run)
    return base / f"{_check_name('video', video)}.{_check_name('token', token)}"


class IncompleteVideo(StorageError):
    """A staging folder that is not the whole video its render wrote: a frame missing
    from its manifest, or a file missing or changed since the manifest was written
    (something removed or overwrote part of it). Never promoted; an infrastructure
    fault, so the job is rendered again."""


def check_complete(staging: Path, frames: Sequence[int]) -> VideoManifest:
    """Refuse a staging folder that is not a complete video of ``frames``.

    Every frame must be in the manifest, and every frame's image and mask (and every
    other file the manifest lists) must be there with the checksum it records. Returns
    the manifest. Raises :class:`IncompleteVideo` naming what is missing.
    """
    staging = Path(staging)
    try:
        manifest = read_manifest(staging)
    except DataError as exc:
        raise IncompleteVideo(f"{staging}: no readable {MANIFEST}: {exc}") from exc
    listed = {f.frame: f for f in manifest.frames}
    problems: list[str] = []
    missing = [int(f) for f in frames if int(f) not in listed]
    if missing:
        problems.append(f"frames {missing} are not in {MANIFEST}")
    needed = {rel for f in manifest.frames for rel in (f.image, f.mask)}
    unlisted = sorted(needed - manifest.checksums.keys())
    if unlisted:
        problems.append(f"no checksum for {_first(unlisted)}")
    absent, changed = [], []
    for rel, digest in sorted(manifest.checksums.items()):
        path = staging / rel
        if not path.is_file():
            absent.append(rel)
        elif sha256_file(path) != digest:
            changed.append(rel)
    if absent:
        problems.append(f"missing {_first(absent)}")
    if changed:
        problems.append(f"checksum mismatch for {_first(changed)}")
    if problems:
        raise IncompleteVideo(f"{staging} is not a complete video: " + "; ".join(problems))
    return manifest


def _first(names: list[str], n: int = 3) -> str:
    more = f" and {len(names) - n} more" if len(names) > n else ""
    return ", ".join(names[:n]) + more


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class ManifestFrame(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    frame: int
    image: str
    mask: str
    coverage: float = Field(description="Fraction of the frame the blanket covers.")


class VideoManifest(BaseModel):
    """``meta.json`` of one video: enough to reproduce it and to verify its files."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    schema_version: Literal[1] = 1
    video: str
    split: str
    sequence: str
    subject: int
    #: The job's spec, its paths relative to the run's roots (``farm.storage.run_roots``).
    spec: JobSpec
    #: The attempt folder that rendered it (``attempt<N>.<token>``): which attempt won.
    attempt: str = ""
    result: JobResult
    settings: dict = Field(description="Scene and render settings used (also inside spec).")
    versions: dict[str, str]
    frames: list[ManifestFrame]
    checksums: dict[str, str] = Field(description="sha256 of every file, by relative path.")
    created_at: str


def write_manifest(
    video_root: Path,
    spec: JobSpec,
    result: JobResult,
    frames: list[ManifestFrame],
    *,
    attempt: str = "",
    extra_versions: dict[str, str] | None = None,
) -> VideoManifest:
    """Checksum every file in ``video_root`` and write its ``meta.json``."""
    video_root = Path(video_root)
    checksums = {
        p.relative_to(video_root).as_posix(): sha256_file(p)
        for p in sorted(video_root.rglob("*"))
        if p.is_file() and p.name != MANIFEST
    }
    manifest = VideoManifest(
        video=spec.video_name,
        split=spec.split,
        sequence=spec.sequence,
        subject=spec.subject,
        spec=spec,
        attempt=attempt,
        result=result,
        settings={
            "scene": spec.scene.model_dump(mode="json"),
            "profile": spec.profile.model_dump(mode="json"),
            "device": spec.device.model_dump(mode="json"),
        },
        versions={**result.versions, **(extra_versions or {})},
        frames=frames,
        checksums=checksums,
        created_at=datetime.now(UTC).isoformat(timespec="seconds"),
    )
    tmp = video_root / (MANIFEST + ".tmp")
    tmp.write_text(manifest.model_dump_json(indent=2))
    tmp.replace(video_root / MANIFEST)
    return manifest


def read_manifest(path: Path) -> VideoManifest:
    """Read a video's ``meta.json`` (a video folder or the file itself)."""
    path = Path(path)
    if path.is_dir():
        path = path / MANIFEST
    try:
        return VideoManifest.model_validate_json(path.read_text())
    except OSError as exc:
        raise DataError(path, None, "a readable video manifest", str(exc)) from exc
    except ValidationError as exc:
        first = exc.errors()[0]
        key = ".".join(str(x) for x in first["loc"]) or None
        raise DataError(path, key, "a valid video manifest", first["msg"]) from exc


def promote(staging: Path, final: Path) -> bool:
    """Move a complete video into place with one rename; False if one is already there.

    Both paths must be on one filesystem (the staging folder lives under the output
    root for that reason). ``os.rename`` would silently replace an *empty* directory,
    so an existing ``final`` is refused first; a non-empty one makes the rename fail.
    """
    staging, final = Path(staging), Path(final)
    if not (staging / MANIFEST).is_file():
        raise ValueError(f"{staging} has no {MANIFEST}: only complete videos are promoted")
    if final.exists():
        return False
    final.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.rename(staging, final)
    except OSError as exc:
        if exc.errno in (errno.ENOTEMPTY, errno.EEXIST):
            return False
        raise
    return True


@dataclass(frozen=True, order=True)
class VideoKey:
    """One video's place in the layout: ``<split>/<sequence>/<video>``."""

    split: str
    sequence: str
    video: str

    def __post_init__(self) -> None:
        video_dir(Path(), self.split, self.sequence, self.video)  # refuses unsafe names

    @property
    def rel(self) -> str:
        return f"{self.split}/{self.sequence}/{self.video}"

    @property
    def manifest_rel(self) -> str:
        return f"{self.rel}/{MANIFEST}"
