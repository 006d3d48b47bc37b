"""An output root in an object store (``s3://bucket/prefix``), through fsspec (s3fs).

The endpoint and the credentials come from :class:`~farm.settings.FarmSettings`
(``FARM_S3_*``), or botocore's usual chain (``AWS_*`` variables, a shared-credentials
file, an instance role).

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
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Callable
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from farm.contract import SPLITS
from farm.errors import DataError, SettingsError, StorageError
from farm.storage.layout import (
    MANIFEST,
    VideoKey,
    VideoManifest,
    sha256_file,
)
from farm.storage.output_root import URL, OutputRoot, Promotion, check_rel, split_url
from farm.storage.paths import scratch_log_path, scratch_staging_dir

if TYPE_CHECKING:
    from fsspec import AbstractFileSystem

    from farm.settings import FarmSettings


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
        self.bucket, self.prefix = split_url(url)
        self.scheme = URL.match(url)["scheme"].lower()  # type: ignore[index]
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
        return scratch_staging_dir(scratch, check_rel(run), check_rel(video), check_rel(token))

    def local_log_path(self, work_root: Path, rel: str) -> Path:
        return scratch_log_path(work_root, check_rel(rel))

    def publish_log(self, local: Path, rel: str) -> str:
        try:
            self.fs.put_file(str(local), self._key(rel), timeout=self.settings.s3_upload_timeout_s)
        except self._errors as exc:
            raise self._fail(f"could not upload the log {local}", exc) from exc
        Path(local).unlink(missing_ok=True)  # the store has it; scratch disks fill up
        return self.location_of(rel)

    def write_bytes(self, rel: str, data: bytes) -> None:
        try:  # one PUT: the object appears whole or not at all
            self.fs.pipe_file(self._key(rel), data)
        except self._errors as exc:
            raise self._fail(f"could not write {rel}", exc) from exc

    def create_bytes(self, rel: str, data: bytes) -> bool:
        key = self._key(rel)
        try:
            if self.fs.exists(key):
                return False
            # An exclusive PUT (If-None-Match) where the server supports it; then read
            # back, so a writer whose object was overwritten by a racing one knows it lost.
            self.fs.pipe_file(key, data, mode="create")
        except self._errors as exc:
            if self.exists(rel):
                return False
            raise self._fail(f"could not create {rel}", exc) from exc
        try:
            return bool(self.fs.cat_file(key) == data)
        except self._errors as exc:
            raise self._fail(f"could not read back {rel}", exc) from exc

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

    def _place(self, staging: Path, key: VideoKey, still_owner: Callable[[], bool]) -> Promotion:
        manifest_file = staging / MANIFEST
        if not manifest_file.is_file():
            raise ValueError(f"{staging} has no {MANIFEST}: only complete videos are promoted")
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
        if not still_owner():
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
