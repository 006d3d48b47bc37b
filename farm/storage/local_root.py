"""An output root on a filesystem: local disk, or a shared filesystem (NFS, Lustre)
that every worker mounts at the same path.

A video is written under ``<out>/.staging/`` and promoted with one ``os.rename``
(:func:`farm.storage.layout.promote`), so a reader sees all of it or nothing. Logs
and cloth tracks are written in place under the root.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Callable
from pathlib import Path

from farm.contract import SPLITS
from farm.errors import StorageError
from farm.storage.layout import (
    MANIFEST,
    VideoKey,
    VideoManifest,
    staging_dir,
    video_dir,
)
from farm.storage.layout import promote as promote_by_rename
from farm.storage.layout import read_manifest as read_manifest_file
from farm.storage.output_root import OutputRoot, Promotion, check_rel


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

    def _written_beside(self, rel: str, data: bytes) -> tuple[Path, Path]:
        """``data`` in a temporary file beside ``rel``'s target: (target, temporary)."""
        target = self.path / check_rel(rel)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
        tmp.write_bytes(data)
        return target, tmp

    def write_bytes(self, rel: str, data: bytes) -> None:
        target, tmp = self._written_beside(rel, data)
        tmp.replace(target)

    def create_bytes(self, rel: str, data: bytes) -> bool:
        target, tmp = self._written_beside(rel, data)
        try:  # a hard link is made whole, and only where no file is: exclusive, also on NFS
            os.link(tmp, target)
        except FileExistsError:
            return False
        finally:
            tmp.unlink(missing_ok=True)
        return True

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

    def _place(self, staging: Path, key: VideoKey, still_owner: Callable[[], bool]) -> Promotion:
        if not still_owner():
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
