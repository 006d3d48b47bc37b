"""What every route of the dashboard shares, and how a route gets at it.

One :class:`Dashboard` per app holds the ledger connection, the token, the output root
and the caches that make pages quick at 100,000 jobs (a :class:`RunTracker` per run, the
runs' settings, the object stores opened). :func:`create_app` keeps it on
``app.state.dashboard``; routes ask for it with the :data:`DashboardDep` dependency rather
than closing over it, so each area of routes can live in its own module.

A job's pictures come from the video at its place under the output root only when that
video is the job's own (:meth:`Dashboard.own_video`): the manifest there must be of
the same job spec, compared by the canonical digest the worker compares before it
reuses a promoted video. Another run (another ledger, or ``--output-root`` pointing at
another run's output) can have a video of the same name there, and a failed job has no
video at all.
"""

from __future__ import annotations

import contextlib
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated
from urllib.parse import quote

from fastapi import Depends, HTTPException, Request

from farm.compositing import PREVIEW_NAME
from farm.dashboard.files import relative_url_path
from farm.errors import DataError
from farm.operator.logs import latest_render
from farm.operator.tracker import JobRow, RunTracker
from farm.scheduler.connection import LedgerConnection
from farm.scheduler.ledger import JobRecord, JobState
from farm.scheduler.plan import RunSettings
from farm.storage.layout import MANIFEST, VideoKey, read_manifest
from farm.storage.paths import video_location
from farm.storage.roots import OutputRoot, StorageError, open_root
from farm.worker.procedure import canonical_digest


@dataclass
class Dashboard:
    """What the routes share: the ledger, the token, the output root and caches."""

    conn: LedgerConnection
    token: str
    output_root: Path | None = None  # overrides the run's (a different mount)
    #: The ``Host`` names served (farm.dashboard.hosts.allowed_hosts; IP literals always).
    hosts: frozenset[str] = frozenset({"localhost"})
    _stores: dict[str, OutputRoot] = field(default_factory=dict)
    _complete: set[tuple[str, str]] = field(default_factory=set)  # (job id, video rel)
    #: The canonical digest of a manifest's spec, by (path, mtime, size) of meta.json.
    _digests: dict[tuple[str, int, int], str] = field(default_factory=dict)
    default_run: str | None = None
    poll_s: float = 3.0
    _trackers: dict[str, RunTracker] = field(default_factory=dict)
    _runs: dict[str, RunSettings] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def ledger(self):  # noqa: ANN201 - a Ledger
        return self.conn.ledger

    def run_settings(self, run: str) -> RunSettings:
        with self._lock:
            if run not in self._runs:
                rs = self.ledger.get_run(run)
                if rs is None:
                    raise HTTPException(404, f"no run {run!r} in the ledger")
                self._runs[run] = rs
            return self._runs[run]

    def tracker(self, run: str) -> RunTracker:
        self.run_settings(run)
        with self._lock:
            if run not in self._trackers:
                self._trackers[run] = RunTracker(self.ledger, run)
            return self._trackers[run]

    def reconnect(self) -> bool:
        """After the ledger's server went away: find it again (see
        :meth:`LedgerConnection.reconnect`) and drop what was read through the old one."""
        with self._lock:
            ok = self.conn.reconnect()
            if ok:
                self._trackers.clear()
                self._runs.clear()
            return ok

    def warm(self) -> None:
        """Read every run's jobs once, so the first page is quick (a background thread
        at start: at 100,000 jobs the first full read takes seconds)."""
        for run in self.ledger.runs():
            with contextlib.suppress(Exception):
                self.tracker(run).refresh()

    def touch(self, run: str, ids: list[str]) -> None:
        with self._lock:
            tracker = self._trackers.get(run)
        if tracker is not None:
            tracker.touch(ids)

    def root(self, run: str) -> Path:
        return self.output_root or self.run_settings(run).output_root

    def file_url(self, run: str, path: Path | None) -> str | None:
        """URL of a file inside the run's output root (None if it is not there)."""
        if path is None or not Path(path).is_file():
            return None
        rel = relative_url_path(self.root(run), path)
        return f"/files/{quote(run)}/{quote(rel)}" if rel else None

    def video_dir(self, rec: JobRecord | JobRow) -> Path:
        """The video's folder under the root the dashboard serves (the ledger's path
        when it is inside that root; else the standard layout under it)."""
        root = self.root(rec.run if isinstance(rec, JobRecord) else rec.id.split("/", 1)[0])
        if isinstance(rec, JobRecord) and relative_url_path(root, Path(rec.output)):
            return Path(rec.output)
        return Path(video_location(root, rec.split, rec.sequence, rec.video))

    def _folder_manifest_digest(self, folder: Path) -> str | None:
        """The canonical digest of the spec in ``folder``'s manifest (None: no readable
        manifest); read once per version of the file."""
        path = folder / MANIFEST
        try:
            st = path.stat()
        except OSError:
            return None
        key = (str(path), st.st_mtime_ns, st.st_size)
        with self._lock:
            digest = self._digests.get(key)
        if digest is None:
            try:
                digest = canonical_digest(read_manifest(path).spec)
            except (DataError, OSError):
                return None
            with self._lock:
                self._digests[key] = digest
        return digest

    def _object_video_is_own(self, store: OutputRoot, rec: JobRecord) -> bool:
        """The same for an object store; only a match is remembered (a manifest is
        never taken back, and a job without its video now may have it later)."""
        key = VideoKey(rec.split, rec.sequence, rec.video)
        with self._lock:
            if (rec.id, key.rel) in self._complete:
                return True
        try:
            manifest = store.read_manifest(key)
        except (StorageError, DataError):
            return False
        if manifest is None or canonical_digest(manifest.spec) != _spec_digest(rec):
            return False
        with self._lock:
            self._complete.add((rec.id, key.rel))
        return True

    def own_video(self, rec: JobRecord) -> bool:
        """Whether the video at the job's place under the root is this job's: its
        manifest holds this job's spec (equal canonical digests, as the worker checks
        before it completes a job from a video already there). A video of the same
        name from another run, or one rendered with other settings, is not."""
        store = self.object_store(rec.run)
        if store is not None:
            return self._object_video_is_own(store, rec)
        digest = self._folder_manifest_digest(self.video_dir(rec))
        return digest is not None and digest == _spec_digest(rec)

    def object_store(self, run: str) -> OutputRoot | None:
        """The run's output root when it is an object store (None: a path)."""
        location = self.output_root or self.run_settings(run).output_root
        if isinstance(location, Path):
            return None
        with self._lock:
            if run not in self._stores:
                self._stores[run] = open_root(location, self.conn.settings)
            return self._stores[run]

    def _object_thumbnail(self, store: OutputRoot, rec: JobRecord) -> tuple[str | None, str]:
        """The contact sheet of the job's complete video (its manifest is there, and of
        this job); a running job's frames are on its worker's own disk, out of reach."""
        if not self._object_video_is_own(store, rec):
            return None, "preview"
        key = VideoKey(rec.split, rec.sequence, rec.video)
        return f"/files/{quote(rec.run)}/{quote(f'{key.rel}/{PREVIEW_NAME}')}", "preview"

    def thumbnail(self, rec: JobRecord) -> tuple[str | None, str]:
        """(URL, kind) of the picture that shows a job: its contact sheet once
        promoted (its own video's: :meth:`own_video`), the newest rendered frame while
        it runs (from its own attempt's work folder)."""
        store = self.object_store(rec.run)
        if store is not None:
            return self._object_thumbnail(store, rec)
        if rec.state is JobState.RUNNING:
            return self.file_url(rec.run, latest_render(self.root(rec.run), rec)), "live"
        if not self.own_video(rec):
            return None, "preview"
        return self.file_url(rec.run, self.video_dir(rec) / PREVIEW_NAME), "preview"


def dashboard_of(request: Request) -> Dashboard:
    """The :class:`Dashboard` of the app serving ``request`` (set by ``create_app``)."""
    return request.app.state.dashboard


async def _dashboard_dependency(request: Request) -> Dashboard:
    # async: FastAPI would run a plain function in its thread pool, one more hop per request.
    return dashboard_of(request)


#: A route parameter that FastAPI fills with the app's :class:`Dashboard`.
DashboardDep = Annotated[Dashboard, Depends(_dashboard_dependency)]


def _spec_digest(rec: JobRecord) -> str | None:
    """The canonical digest of the job's spec; None when the ledger's spec does not
    parse (such a job has failed as bad input, farm.worker.job_record, and owns no video)."""
    try:
        return canonical_digest(rec.spec)
    except ValueError:  # pydantic's ValidationError
        return None
