"""The output root's interface: where finished videos live, on a filesystem or in an
object store (:mod:`~farm.storage.local_root`, :mod:`~farm.storage.object_root`), what
a promotion did, and the spelling of a location (ARCHITECTURE.md, "Output roots").
"""

from __future__ import annotations

import contextlib
import json
import re
import shutil
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from enum import StrEnum
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Annotated

from pydantic import PlainSerializer, PlainValidator, WithJsonSchema

from farm.contract import SPLITS
from farm.errors import SettingsError
from farm.storage.layout import MANIFEST, VideoKey, VideoManifest, check_complete
from farm.storage.paths import FARM_DIR, LOGS_DIR, run_roots_rel

if TYPE_CHECKING:
    pass

#: Object-store schemes this build can write (``s3fs`` is installed with the farm).
SUPPORTED_SCHEMES = ("s3",)
#: A location written as a URL: its scheme and the rest.
URL = re.compile(r"^(?P<scheme>[A-Za-z][A-Za-z0-9+.-]*)://(?P<rest>.*)$")
# S3's bucket naming rules (lower case, digits, dots and hyphens, 3 to 63 characters).
_BUCKET = re.compile(r"^[a-z0-9][a-z0-9.-]{1,61}[a-z0-9]$")
_PART = re.compile(r"^[A-Za-z0-9_.=+-]{1,255}$")
_REL_PART = re.compile(r"^[A-Za-z0-9_.-]{1,255}$")


class Promotion(StrEnum):
    """What :meth:`OutputRoot.promote` did."""

    PROMOTED = "promoted"  # the video is in place, written by this call
    EXISTS = "exists"  # a complete video (a manifest) was already there; nothing written
    LOST = "lost"  # the caller stopped owning the job before the manifest was written


# -- locations ---------------------------------------------------------------------------


def normalize_location(value: object) -> Path | str:
    """An output root as given on a command line or in the ledger: a :class:`Path` for
    a filesystem path (``file://`` URLs included), the URL itself (without a trailing
    slash) for an object store; SettingsError for anything else (pydantic fields see it
    as a ValueError)."""
    if isinstance(value, Path):
        return value
    if not isinstance(value, str) or not value:
        raise SettingsError(f"an output root must be a path or a URL, got {value!r}")
    m = URL.match(value)
    if m is None:
        return Path(value)
    scheme = m["scheme"].lower()
    if scheme == "file":
        return Path(m["rest"] or "/")
    bucket, prefix = split_url(value)
    return f"{scheme}://{bucket}" + (f"/{prefix}" if prefix else "")


def _validate_location(value: object) -> Path | str:
    try:
        return normalize_location(value)
    except SettingsError as exc:
        raise ValueError(str(exc)) from None


#: A pydantic field type for an output root: ``Path`` or an object-store URL ``str``.
#: A plain ``Path`` field would turn ``s3://bucket/x`` into ``s3:/bucket/x``.
OutputLocation = Annotated[
    Path | str,
    PlainValidator(_validate_location),
    PlainSerializer(str, return_type=str, when_used="json"),
    WithJsonSchema({"type": "string", "description": "a path or an s3://bucket/prefix URL"}),
]


def split_url(url: str) -> tuple[str, str]:
    """(bucket, prefix) of a supported object-store URL; SettingsError names the fault."""
    m = URL.match(url)
    if m is None:
        raise SettingsError(f"output root {url!r} is not a URL")
    scheme = m["scheme"].lower()
    if scheme not in SUPPORTED_SCHEMES:
        raise SettingsError(
            f"output root {url!r}: scheme {scheme!r} is not supported; use a path or"
            f" {', '.join(s + '://bucket/prefix' for s in SUPPORTED_SCHEMES)}"
        )
    bucket, _, prefix = m["rest"].partition("/")
    if not _BUCKET.match(bucket):
        raise SettingsError(
            f"output root {url!r}: bucket {bucket!r} is not a valid bucket name"
            " (3-63 characters: lower-case letters, digits, '.', '-')"
        )
    parts = [p for p in prefix.split("/") if p]
    for p in parts:
        if not _PART.match(p) or p in (".", ".."):
            raise SettingsError(
                f"output root {url!r}: prefix part {p!r} is not allowed"
                " (letters, digits and _ . = + - only)"
            )
    return bucket, "/".join(parts)


def check_rel(rel: str) -> str:
    """A relative file name inside an output root, refused if it could leave it."""
    if "\x00" in rel or "\\" in rel or rel.startswith("/"):
        raise ValueError(f"{rel!r} is not a relative path inside the output root")
    parts = PurePosixPath(rel).parts
    if not parts or any(p in (".", "..") or not _REL_PART.match(p) for p in parts):
        raise ValueError(f"{rel!r} is not a safe relative path inside the output root")
    return "/".join(parts)


# -- the output root ------------------------------------------------------------------------


class OutputRoot(ABC):
    """Where finished videos are promoted to and read from (see the module doc)."""

    is_local: bool = False

    # -- identity ---------------------------------------------------------------------

    @property
    @abstractmethod
    def location(self) -> str:
        """The root as a path or URL (what the ledger records)."""

    @abstractmethod
    def video_location(self, key: VideoKey) -> str:
        """The video's folder as a path or URL."""

    def location_of(self, rel: str) -> str:
        return f"{self.location.rstrip('/')}/{check_rel(rel)}"

    # -- writing ----------------------------------------------------------------------

    @abstractmethod
    def staging_dir(self, scratch: Path, run: str, video: str, token: str) -> Path:
        """The local folder one attempt writes its video into before promotion
        (``scratch`` is the worker's work root)."""

    @abstractmethod
    def local_log_path(self, work_root: Path, rel: str) -> Path:
        """Where a worker writes a log that ends up at ``rel`` under the root."""

    @abstractmethod
    def publish_log(self, local: Path, rel: str) -> str:
        """Make a finished attempt's log available at ``rel``; returns its location."""

    @abstractmethod
    def write_bytes(self, rel: str, data: bytes) -> None:
        """Write a small file at ``rel`` under the root, whole or not at all."""

    @abstractmethod
    def create_bytes(self, rel: str, data: bytes) -> bool:
        """Write a small file at ``rel`` only if none is there, whole or not at all:
        True if this call created it, False if a file was there or another writer's
        create won the race."""

    @abstractmethod
    def local_track_path(self, work: Path, rel: str) -> Path:
        """Where this attempt's Blender writes (a simulation) or reads (a render) the
        cloth track that lives at ``rel`` under the root; ``work`` is the attempt's
        work folder."""

    @abstractmethod
    def publish_track(self, local: Path, rel: str) -> str:
        """Make a finished simulation's track (the file ``local``) readable at ``rel``
        by every render worker; returns its location. :class:`StorageError` when it
        could not be put there (nothing is at ``rel`` then, or what was before)."""

    @abstractmethod
    def fetch_track(self, rel: str, dest: Path) -> Path:
        """The cloth track at ``rel``, available at ``dest`` (a download, or nothing to
        do when ``dest`` is the track itself); returns ``dest``. FileNotFoundError, naming
        the track's location, when there is no track at ``rel``; StorageError when the
        root could not be read."""

    def promote(
        self,
        staging: Path,
        key: VideoKey,
        *,
        still_owner: Callable[[], bool] | None = None,
        frames: Sequence[int] | None = None,
    ) -> Promotion:
        """Put a complete staged video (with its ``meta.json``) in place at ``key``.

        Never replaces a complete video that is already there (EXISTS). ``still_owner``
        is asked right before the video becomes visible; False there gives LOST and
        leaves no manifest. ``frames`` (the frames the render says it wrote) are
        checked first (:func:`~farm.storage.layout.check_complete`): a staging folder
        that lacks one of them, or any file its manifest lists, raises
        :class:`~farm.storage.layout.IncompleteVideo` and nothing is promoted.
        """
        if frames is not None:
            check_complete(staging, frames)
        return self._place(Path(staging), key, still_owner or (lambda: True))

    @abstractmethod
    def _place(self, staging: Path, key: VideoKey, still_owner: Callable[[], bool]) -> Promotion:
        """The backend's part of :meth:`promote`, once the staged video is complete."""

    @abstractmethod
    def occupied(self, key: VideoKey) -> bool:
        """Something is at ``key`` that a promotion must not replace (a folder on a
        filesystem; a manifest in an object store, where files without one are the
        remains of an interrupted upload and are replaced)."""

    # -- reading ----------------------------------------------------------------------

    @abstractmethod
    def read_manifest(self, key: VideoKey) -> VideoManifest | None:
        """The video's manifest, None when it has none (not there, or not complete);
        DataError when it is there but unreadable."""

    def manifest_bytes(self, key: VideoKey) -> bytes | None:
        try:
            return self.read_bytes(key.manifest_rel)
        except FileNotFoundError:
            return None

    @abstractmethod
    def videos(self, splits: tuple[str, ...] = SPLITS) -> list[VideoKey]:
        """Every complete video (every manifest), sorted."""

    @abstractmethod
    def read_bytes(self, rel: str) -> bytes:
        """The content of a file under the root; FileNotFoundError when absent."""

    @abstractmethod
    def exists(self, rel: str) -> bool:
        """Whether a file is there (use :meth:`read_manifest` to ask about a video)."""

    def read_published(self, rel: str) -> bytes:
        """A file that readers may trust: part of a complete video (listed in its
        manifest, or the manifest itself) or a published log. FileNotFoundError for
        anything else, e.g. the frames of an upload that never got its manifest."""
        parts = check_rel(rel).split("/")
        if len(parts) >= 4 and parts[0] in SPLITS:
            try:
                key = VideoKey(*parts[:3])
            except ValueError:
                raise FileNotFoundError(rel) from None
            inner = "/".join(parts[3:])
            manifest = self.read_manifest(key)
            if manifest is None or (inner != MANIFEST and inner not in manifest.checksums):
                raise FileNotFoundError(f"{rel} is not part of a complete video")
            return self.read_bytes(rel)
        if len(parts) >= 3 and parts[:2] == [FARM_DIR, LOGS_DIR]:
            return self.read_bytes(rel)
        raise FileNotFoundError(rel)

    @abstractmethod
    def fetch_video(self, key: VideoKey, dest: Path) -> Path:
        """A local folder with the complete video (its files checked against the
        manifest's checksums): the video's own folder on a filesystem, a download into
        ``dest`` from an object store."""

    def mirror(self, dest: Path) -> Path:
        """A local folder laid out like the root, holding its complete videos.

        A filesystem root is its own mirror. From an object store, each complete
        video is downloaded into ``dest`` (only when its manifest changed since the
        last mirror), and videos no longer complete there are removed from ``dest``.
        """
        dest = Path(dest)
        dest.mkdir(parents=True, exist_ok=True)
        wanted = self.videos()
        keep: set[str] = set()
        runs: set[str] = set()
        for key in wanted:
            keep.add(key.rel)
            data = self.manifest_bytes(key)
            if data is None:  # gone since the listing
                continue
            with contextlib.suppress(ValueError, KeyError, TypeError):
                runs.add(str(json.loads(data)["spec"]["run"]))
            local = dest / key.rel
            with contextlib.suppress(OSError):
                if (local / MANIFEST).read_bytes() == data:
                    continue
            self.fetch_video(key, local)
        for manifest in sorted(dest.glob(f"*/*/*/{MANIFEST}")):
            folder = manifest.parent
            rel = folder.relative_to(dest).as_posix()
            if rel not in keep and folder.parts[-3] in SPLITS:
                shutil.rmtree(folder, ignore_errors=True)
        for tmp in dest.glob("*/*/.*.fetch"):  # a download that was cut off
            shutil.rmtree(tmp, ignore_errors=True)
        self._mirror_run_roots(runs, dest)
        return dest

    def _mirror_run_roots(self, runs: set[str], dest: Path) -> None:
        """The recorded roots of the mirrored videos' runs, which their manifests are
        relative to (a run that recorded none is left without)."""
        for run in sorted(runs):
            rel = run_roots_rel(run)
            try:
                data = self.read_bytes(rel)
            except FileNotFoundError:
                continue
            local = dest / rel
            with contextlib.suppress(OSError):
                if local.read_bytes() == data:
                    continue
            local.parent.mkdir(parents=True, exist_ok=True)
            local.write_bytes(data)

    @abstractmethod
    def check(self) -> None:
        """Fail early, naming the fault, if the root cannot be used (``farm submit``)."""

    def describe(self) -> str:
        return self.location
