"""Where a finished video lives, and how it gets there without ever being half there.

Layout (paper, section Format; design.md)::

    <out>/<split>/<sequence>/<video>/image_XXXXX.jpg   source frame numbers
    <out>/<split>/<sequence>/<video>/masks/image_XXXXX.png   blanket alpha per frame
    <out>/<split>/<sequence>/<video>/labels.npz        per-frame ground truth (farm.labels)
    <out>/<split>/<sequence>/<video>/meta.json         spec, result, settings, versions, checksums
    <out>/<split>/<sequence>/<video>/preview.jpg       contact sheet for review

A video is written under ``<out>/.staging/<video>.<token>`` (one token per attempt)
and promoted with one ``os.rename`` of the directory, atomic on one filesystem, so a
reader sees either no video or all of it. Promotion never replaces a video that is
already there: the first complete attempt wins.
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from farm.contract import SPLITS, JobResult, JobSpec
from farm.errors import DataError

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


def staging_dir(out: Path, video: str, token: str) -> Path:
    """The per-attempt folder a video is written into before promotion."""
    return Path(out) / STAGING / f"{_check_name('video', video)}.{_check_name('token', token)}"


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
    spec: JobSpec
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


def verify_checksums(video: Path) -> list[str]:
    """Relative paths whose content no longer matches the manifest (empty: intact)."""
    video = Path(video)
    manifest = read_manifest(video)
    bad = []
    for rel, digest in manifest.checksums.items():
        p = video / rel
        if not p.is_file() or sha256_file(p) != digest:
            bad.append(rel)
    return bad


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
