"""The output root: where finished videos live, on a filesystem or in an object store.

One concept, two kinds of place:

- a **path** (local disk, or a shared filesystem such as NFS or Lustre that every
  worker mounts at the same path). A video is written under ``<out>/.staging/`` and
  promoted with one ``os.rename`` (:func:`farm.storage.layout.promote`), so a reader
  sees all of it or nothing.
- an **object-store URL**, ``s3://bucket/prefix``, written through fsspec (s3fs), so a
  cloud cluster needs no shared filesystem. The endpoint and the credentials come
  from :class:`~farm.settings.FarmSettings` (``FARM_S3_*``), or botocore's usual chain
  (``AWS_*`` variables, a shared-credentials file, an instance role).

An object store has no atomic rename of a folder, so the **manifest is the commit**:
a video is complete only when its ``meta.json`` exists, and the manifest is uploaded
last, after every frame, mask and preview it lists. An upload that dies half-way leaves
files without a manifest; nothing reads those (the export, the dashboard and the
worker's already-promoted check go by manifests, never by a bare listing), and the
next attempt of the job uploads the video again over them. A manifest that is already
there is never overwritten (checked before the upload, and with an exclusive
``If-None-Match`` write where the server supports it): the first complete attempt wins,
as with the rename.

The staging folder of an object-store root is on the worker's own disk (its work
root), and so are the Blender logs while the job runs; each attempt's log is uploaded
to ``<prefix>/.farm/logs/`` when the attempt ends.

A split run's cloth tracks (:mod:`farm.render.cloth_track`) live at the same relative
name in both kinds of root, ``.farm/tracks/<run>/<split>/<video>.npz``
(:func:`farm.storage.paths.cloth_track_rel`). Under a path, Blender writes and reads
the file in place (it writes beside and renames, so a track is whole or absent). In an
object store, Blender writes and reads a copy in the attempt's work folder
(:meth:`OutputRoot.local_track_path`); the worker uploads a finished simulation's track
(:meth:`OutputRoot.publish_track`) before it completes the simulation, and downloads
it before a render (:meth:`OutputRoot.fetch_track`). One PUT per track: an object
store makes an object visible whole or not at all, so no render reads half a track.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from enum import StrEnum
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Annotated, Any

from pydantic import PlainSerializer, PlainValidator, ValidationError, WithJsonSchema

from farm.contract import SPLITS
from farm.errors import DataError, SettingsError, StorageError
from farm.storage.layout import (
    MANIFEST,
    STAGING,
    VideoKey,
    VideoManifest,
    check_complete,
    sha256_file,
    staging_dir,
    video_dir,
)
from farm.storage.layout import promote as promote_by_rename
from farm.storage.layout import read_manifest as read_manifest_file
from farm.storage.paths import FARM_DIR, LOGS_DIR

if TYPE_CHECKING:
    from fsspec import AbstractFileSystem

    from farm.settings import FarmSettings

#: Object-store schemes this build can write (``s3fs`` is installed with the farm).
SUPPORTED_SCHEMES = ("s3",)
_URL = re.compile(r"^(?P<scheme>[A-Za-z][A-Za-z0-9+.-]*)://(?P<rest>.*)$")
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
    m = _URL.match(value)
    if m is None:
        return Path(value)
    scheme = m["scheme"].lower()
    if scheme == "file":
        return Path(m["rest"] or "/")
    bucket, prefix = _split_url(value)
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


def _split_url(url: str) -> tuple[str, str]:
    """(bucket, prefix) of a supported object-store URL; SettingsError names the fault."""
    m = _URL.match(url)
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

    @staticmethod
    def open(location: str | Path, settings: FarmSettings | None = None) -> OutputRoot:
        """The output root at a path or an object-store URL (endpoint and credentials
        from ``settings``, default: the ``FARM_*`` environment)."""
        loc = normalize_location(location)
        if isinstance(loc, Path):
            return LocalRoot(loc)
        if not isinstance(loc, str):
            raise SettingsError(f"output root {location!r} is neither a path nor a URL")
        if settings is None:
            from farm.settings import FarmSettings

            settings = FarmSettings()
        return ObjectRoot(loc, settings)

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

    @abstractmethod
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
        for key in wanted:
            keep.add(key.rel)
            data = self.manifest_bytes(key)
            if data is None:  # gone since the listing
                continue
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
        return dest

    @abstractmethod
    def check(self) -> None:
        """Fail early, naming the fault, if the root cannot be used (``farm submit``)."""

    def describe(self) -> str:
        return self.location


class LocalRoot(OutputRoot):
    """An output root on a filesystem: promotion is one ``os.rename``."""

    is_local = True

    def __init__(self, path: Path):
        self.path = Path(path)

    @property
    def location(self) -> str:
        return str(self.path)

    def video_location(self, key: VideoKey) -> str:
        return str(self.video_path(key))

    def video_path(self, key: VideoKey) -> Path:
        return video_dir(self.path, key.split, key.sequence, key.video)

    def staging_dir(self, scratch: Path, run: str, video: str, token: str) -> Path:
        # Under the root, not the work root: the rename must not cross filesystems; in
        # the run's own folder, as two runs may share the root.
        return staging_dir(self.path, video, token, run=run)

    def local_log_path(self, work_root: Path, rel: str) -> Path:
        return self.path / check_rel(rel)  # written in place

    def publish_log(self, local: Path, rel: str) -> str:
        target = self.path / check_rel(rel)
        if Path(local) != target:
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(local, target)
        return str(target)

    def local_track_path(self, work: Path, rel: str) -> Path:
        # In place: Blender's write (beside, then renamed) makes it whole or absent, and
        # every render worker mounts the root.
        return self.path / check_rel(rel)

    def publish_track(self, local: Path, rel: str) -> str:
        target = self.path / check_rel(rel)
        if Path(local) != target:  # written elsewhere: copied beside, renamed into place
            tmp = target.with_name(f".{target.name}.{os.getpid()}.publish")
            try:
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(local, tmp)
                os.replace(tmp, target)
            except OSError as exc:
                with contextlib.suppress(OSError):
                    tmp.unlink()
                raise StorageError(
                    f"could not publish the cloth track {local} to {target}: {exc}"
                ) from exc
        return str(target)

    def fetch_track(self, rel: str, dest: Path) -> Path:
        source = self.path / check_rel(rel)
        if not source.is_file():
            raise FileNotFoundError(f"{source}: no such cloth track")
        dest = Path(dest)
        if dest != source:  # a copy elsewhere (the worker reads tracks in place)
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source, dest)
        return dest

    def promote(
        self,
        staging: Path,
        key: VideoKey,
        *,
        still_owner: Callable[[], bool] | None = None,
        frames: Sequence[int] | None = None,
    ) -> Promotion:
        if frames is not None:
            check_complete(staging, frames)
        if still_owner is not None and not still_owner():
            return Promotion.LOST
        try:
            done = promote_by_rename(staging, self.video_path(key))
        except OSError as exc:
            raise StorageError(
                f"could not promote {staging} to {self.video_path(key)}: {exc}"
            ) from exc
        return Promotion.PROMOTED if done else Promotion.EXISTS

    def occupied(self, key: VideoKey) -> bool:
        return self.video_path(key).exists()

    def read_manifest(self, key: VideoKey) -> VideoManifest | None:
        folder = self.video_path(key)
        if not (folder / MANIFEST).is_file():
            return None
        return read_manifest_file(folder)

    def videos(self, splits: tuple[str, ...] = SPLITS) -> list[VideoKey]:
        out: list[VideoKey] = []
        for split in splits:
            if not (self.path / split).is_dir():
                continue
            for manifest in sorted((self.path / split).glob(f"*/*/{MANIFEST}")):
                with contextlib.suppress(ValueError):
                    out.append(VideoKey(split, manifest.parent.parent.name, manifest.parent.name))
        return out

    def read_bytes(self, rel: str) -> bytes:
        return (self.path / check_rel(rel)).read_bytes()

    def exists(self, rel: str) -> bool:
        return (self.path / check_rel(rel)).is_file()

    def fetch_video(self, key: VideoKey, dest: Path) -> Path:
        return self.video_path(key)

    def check(self) -> None:
        # Workers create it; on a shared filesystem it may only be mounted there.
        if self.path.exists() and not self.path.is_dir():
            raise StorageError(f"output root {self.path} exists and is not a directory")

    def mirror(self, dest: Path) -> Path:
        return self.path


def _s3_options(settings: FarmSettings) -> dict[str, Any]:
    """s3fs options from the settings: endpoint, region, credentials, timeouts."""
    region = settings.s3_region or os.environ.get("AWS_DEFAULT_REGION") or "us-east-1"
    opts: dict[str, Any] = {
        # Every check reads the store itself: another worker may have written since.
        "use_listings_cache": False,
        "skip_instance_cache": True,
        "client_kwargs": {"region_name": region},
        "config_kwargs": {
            "connect_timeout": 10,
            "read_timeout": 60,
            "retries": {"max_attempts": 3, "mode": "standard"},
        },
    }
    if settings.s3_endpoint:
        opts["endpoint_url"] = settings.s3_endpoint
    if settings.s3_access_key_id or settings.s3_secret_access_key:
        if not (settings.s3_access_key_id and settings.s3_secret_access_key):
            raise SettingsError(
                "FARM_S3_ACCESS_KEY_ID and FARM_S3_SECRET_ACCESS_KEY must be set together"
            )
        opts["key"] = settings.s3_access_key_id
        opts["secret"] = settings.s3_secret_access_key.get_secret_value()
    return opts


def _drop_expect_continue(params: dict[str, Any], **_: object) -> None:
    """Send request bodies at once instead of waiting for "100 Continue".

    botocore asks for ``Expect: 100-continue`` on every PutObject, and aiohttp then
    waits for the server's go-ahead with no timeout of its own. A server that answers
    the request early and then waits for the body (rclone's S3 server does, when a
    concurrent upload into the same new folder fails) leaves both sides waiting
    forever: an upload that never ends and a worker that never finishes its job.
    Frames and masks are small, so waiting for a go-ahead saves nothing.
    """
    params["headers"].pop("Expect", None)


def _s3_session() -> Any:
    """An aiobotocore session whose clients never send ``Expect: 100-continue``."""
    from aiobotocore.session import get_session

    session = get_session()
    # After botocore's own before-call handler, which adds the header.
    session.register("before-call.s3", _drop_expect_continue)
    return session


def _storage_errors() -> tuple[type[BaseException], ...]:
    """What a failed read or write of the object store raises."""
    errors: list[type[BaseException]] = [OSError]
    with contextlib.suppress(ImportError):
        from botocore.exceptions import BotoCoreError, ClientError

        errors += [BotoCoreError, ClientError]
    return tuple(errors)


class ObjectRoot(OutputRoot):
    """An output root in an object store (``s3://bucket/prefix``): the manifest is the
    commit (see the module doc)."""

    def __init__(self, url: str, settings: FarmSettings, fs: AbstractFileSystem | None = None):
        self.bucket, self.prefix = _split_url(url)
        self.scheme = _URL.match(url)["scheme"].lower()  # type: ignore[index]
        self.url = f"{self.scheme}://{self.bucket}" + (f"/{self.prefix}" if self.prefix else "")
        self.settings = settings
        if fs is None:
            try:
                import s3fs
            except ImportError as exc:  # pragma: no cover - s3fs is a dependency
                raise SettingsError(f"an {self.scheme}:// output root needs s3fs: {exc}") from None
            fs = s3fs.S3FileSystem(session=_s3_session(), **_s3_options(settings))
        self.fs = fs
        self._errors = _storage_errors()

    # -- names ------------------------------------------------------------------------

    @property
    def location(self) -> str:
        return self.url

    def _key(self, rel: str) -> str:
        """The fsspec path (``bucket/prefix/rel``) of a relative name."""
        base = f"{self.bucket}/{self.prefix}" if self.prefix else self.bucket
        return f"{base}/{check_rel(rel)}" if rel else base

    def video_location(self, key: VideoKey) -> str:
        return f"{self.url}/{key.rel}"

    def _fail(self, what: str, exc: BaseException) -> StorageError:
        endpoint = self.settings.s3_endpoint or "AWS S3"
        return StorageError(f"{what} ({self.url} at {endpoint}): {type(exc).__name__}: {exc}")

    # -- writing ----------------------------------------------------------------------

    def staging_dir(self, scratch: Path, run: str, video: str, token: str) -> Path:
        # On the worker's disk, one folder per run (a worker may serve several runs).
        return Path(scratch) / STAGING / check_rel(run) / check_rel(f"{video}.{token}")

    def local_log_path(self, work_root: Path, rel: str) -> Path:
        return Path(work_root) / ".logs" / check_rel(rel)

    def publish_log(self, local: Path, rel: str) -> str:
        try:
            self.fs.put_file(str(local), self._key(rel), timeout=self.settings.s3_upload_timeout_s)
        except self._errors as exc:
            raise self._fail(f"could not upload the log {local}", exc) from exc
        Path(local).unlink(missing_ok=True)  # the store has it; scratch disks fill up
        return self.location_of(rel)

    def local_track_path(self, work: Path, rel: str) -> Path:
        # In the attempt's work folder, so it goes with it (a killed attempt's too: the
        # next attempt of the job removes the work folders of earlier ones).
        return Path(work) / PurePosixPath(check_rel(rel)).name

    def publish_track(self, local: Path, rel: str) -> str:
        # One PUT: the object appears whole or not at all (a multipart upload is not
        # visible before it is completed), and a second attempt's track replaces it.
        try:
            self.fs.put_file(str(local), self._key(rel), timeout=self.settings.s3_upload_timeout_s)
        except self._errors as exc:
            raise self._fail(f"could not upload the cloth track {local} to {rel}", exc) from exc
        return self.location_of(rel)

    def fetch_track(self, rel: str, dest: Path) -> Path:
        dest = Path(dest)
        tmp = dest.with_name(f".{dest.name}.fetch")
        try:
            dest.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # the worker's own disk
            raise StorageError(f"could not make {dest.parent}: {exc}") from exc
        try:
            self.fs.get_file(self._key(rel), str(tmp))
        except FileNotFoundError:
            tmp.unlink(missing_ok=True)
            raise FileNotFoundError(f"{self.location_of(rel)}: no such cloth track") from None
        except self._errors as exc:
            tmp.unlink(missing_ok=True)
            raise self._fail(f"could not download the cloth track {rel}", exc) from exc
        tmp.replace(dest)  # never a half-downloaded track under the name Blender reads
        return dest

    def promote(
        self,
        staging: Path,
        key: VideoKey,
        *,
        still_owner: Callable[[], bool] | None = None,
        frames: Sequence[int] | None = None,
    ) -> Promotion:
        staging = Path(staging)
        manifest_file = staging / MANIFEST
        if not manifest_file.is_file():
            raise ValueError(f"{staging} has no {MANIFEST}: only complete videos are promoted")
        if frames is not None:
            check_complete(staging, frames)
        if self.occupied(key):
            return Promotion.EXISTS
        files = sorted(p for p in staging.rglob("*") if p.is_file() and p != manifest_file)
        rels = [p.relative_to(staging).as_posix() for p in files]
        base = self._key(key.rel)
        try:
            if files:  # concurrent uploads, one batch
                self.fs.put(
                    [str(p) for p in files],
                    [f"{base}/{r}" for r in rels],
                    timeout=self.settings.s3_upload_timeout_s,
                )
            # Remains of an interrupted upload that this video does not have.
            ours = {*rels, MANIFEST}
            stale = [p for p in self._find(base) if p[len(base) + 1 :] not in ours]
        except self._errors as exc:
            raise self._fail(f"could not upload {staging} to {key.rel}", exc) from exc
        if still_owner is not None and not still_owner():
            return Promotion.LOST
        try:
            if stale:
                self.fs.rm(stale)
            if self.occupied(key):  # another attempt finished while this one uploaded
                return Promotion.EXISTS
            self.fs.pipe_file(f"{base}/{MANIFEST}", manifest_file.read_bytes(), mode="create")
        except self._errors as exc:
            if self._manifest_there(key):  # the exclusive write lost to another attempt
                return Promotion.EXISTS
            raise self._fail(f"could not write the manifest of {key.rel}", exc) from exc
        return Promotion.PROMOTED

    def _manifest_there(self, key: VideoKey) -> bool:
        try:
            return self.occupied(key)
        except StorageError:
            return False

    def _find(self, base: str) -> list[str]:
        try:
            return list(self.fs.find(base))
        except FileNotFoundError:
            return []

    def occupied(self, key: VideoKey) -> bool:
        return self.exists(key.manifest_rel)

    def check(self) -> None:
        try:
            self.fs.info(self.bucket)
        except FileNotFoundError:
            raise StorageError(
                f"{self.url}: bucket {self.bucket!r} does not exist at"
                f" {self.settings.s3_endpoint or 'AWS S3'}"
            ) from None
        except self._errors as exc:
            raise self._fail("cannot use the output root", exc) from exc

    # -- reading ----------------------------------------------------------------------

    def read_manifest(self, key: VideoKey) -> VideoManifest | None:
        data = self.manifest_bytes(key)
        if data is None:
            return None
        where = self.location_of(key.manifest_rel)
        try:
            return VideoManifest.model_validate_json(data)
        except ValidationError as exc:
            first = exc.errors()[0]
            field = ".".join(str(x) for x in first["loc"]) or None
            raise DataError(where, field, "a valid video manifest", first["msg"]) from exc

    def videos(self, splits: tuple[str, ...] = SPLITS) -> list[VideoKey]:
        base = self._key("")
        out: list[VideoKey] = []
        try:
            for split in splits:
                for path in self.fs.glob(f"{base}/{split}/*/*/{MANIFEST}"):
                    parts = path[len(base) + 1 :].split("/")
                    if len(parts) == 4:
                        with contextlib.suppress(ValueError):
                            out.append(VideoKey(parts[0], parts[1], parts[2]))
        except self._errors as exc:
            raise self._fail("could not list the manifests", exc) from exc
        return sorted(out)

    def read_bytes(self, rel: str) -> bytes:
        try:
            return self.fs.cat_file(self._key(rel))
        except FileNotFoundError:
            raise
        except self._errors as exc:
            raise self._fail(f"could not read {rel}", exc) from exc

    def exists(self, rel: str) -> bool:
        try:  # not fs.isfile: it answers False when the store cannot be reached
            return self.fs.info(self._key(rel)).get("type") == "file"
        except FileNotFoundError:
            return False
        except self._errors as exc:
            raise self._fail(f"could not look up {rel}", exc) from exc

    def fetch_video(self, key: VideoKey, dest: Path) -> Path:
        data = self.manifest_bytes(key)
        if data is None:
            raise FileNotFoundError(f"{self.video_location(key)} has no {MANIFEST}")
        where = self.location_of(key.manifest_rel)
        try:
            manifest = VideoManifest.model_validate_json(data)
        except ValidationError as exc:
            raise DataError(where, None, "a valid video manifest", str(exc)) from exc
        dest = Path(dest)
        tmp = dest.with_name(f".{dest.name}.fetch")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        rels = [check_rel(r) for r in manifest.checksums]
        base = self._key(key.rel)
        try:
            if rels:
                for r in rels:
                    (tmp / r).parent.mkdir(parents=True, exist_ok=True)
                self.fs.get([f"{base}/{r}" for r in rels], [str(tmp / r) for r in rels])
        except self._errors as exc:
            shutil.rmtree(tmp, ignore_errors=True)
            raise self._fail(f"could not download {key.rel}", exc) from exc
        bad = [r for r in rels if sha256_file(tmp / r) != manifest.checksums[r]]
        if bad:
            shutil.rmtree(tmp, ignore_errors=True)
            raise DataError(where, "checksums", "files that match the manifest", ", ".join(bad))
        (tmp / MANIFEST).write_bytes(data)  # last, as in the store
        shutil.rmtree(dest, ignore_errors=True)
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp.rename(dest)
        return dest
