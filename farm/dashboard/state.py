"""What every route of the dashboard shares, and how a route gets at it.

One :class:`Dashboard` per app holds the ledger connection, the token, the output root
and the caches that make pages quick at 100,000 jobs (a :class:`RunTracker` per run, the
runs' settings, the object stores opened). :func:`create_app` keeps it on
``app.state.dashboard``; routes ask for it with the :data:`DashboardDep` dependency rather
than closing over it, so each area of routes can live in its own module.
"""

from __future__ import annotations

import contextlib
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated
from urllib.parse import quote

from fastapi import Depends, HTTPException, Request

from farm.dashboard.files import relative_url_path
from farm.operator.logs import latest_render
from farm.operator.views import JobRow, RunTracker
from farm.render.compositing import PREVIEW_NAME
from farm.scheduler.connection import LedgerConnection
from farm.scheduler.ledger import JobRecord, JobState
from farm.scheduler.plan import RunSettings
from farm.storage.layout import VideoKey
from farm.storage.paths import video_location
from farm.storage.roots import OutputRoot, StorageError


@dataclass
class Dashboard:
    """What the routes share: the ledger, the token, the output root and caches."""

    conn: LedgerConnection
    token: str
    output_root: Path | None = None  # overrides the run's (a different mount)
    _stores: dict[str, OutputRoot] = field(default_factory=dict)
    _complete: set[tuple[str, str]] = field(default_factory=set)  # (run, video rel)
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

    def object_store(self, run: str) -> OutputRoot | None:
        """The run's output root when it is an object store (None: a path)."""
        location = self.output_root or self.run_settings(run).output_root
        if isinstance(location, Path):
            return None
        with self._lock:
            if run not in self._stores:
                self._stores[run] = OutputRoot.open(location, self.conn.settings)
            return self._stores[run]

    def _object_thumbnail(self, store: OutputRoot, rec: JobRecord) -> tuple[str | None, str]:
        """The contact sheet of a complete video (its manifest is there); a running
        job's frames are on its worker's own disk, out of reach."""
        key = VideoKey(rec.split, rec.sequence, rec.video)
        if (rec.run, key.rel) not in self._complete:
            try:
                if not store.occupied(key):
                    return None, "preview"
            except StorageError:
                return None, "preview"
            self._complete.add((rec.run, key.rel))  # a manifest is never taken back
        return f"/files/{quote(rec.run)}/{quote(f'{key.rel}/{PREVIEW_NAME}')}", "preview"

    def thumbnail(self, rec: JobRecord) -> tuple[str | None, str]:
        """(URL, kind) of the picture that shows a job: its contact sheet once
        promoted, the newest rendered frame while it runs."""
        store = self.object_store(rec.run)
        if store is not None:
            return self._object_thumbnail(store, rec)
        if rec.state is JobState.RUNNING:
            return self.file_url(rec.run, latest_render(self.root(rec.run), rec)), "live"
        return self.file_url(rec.run, self.video_dir(rec) / PREVIEW_NAME), "preview"


def dashboard_of(request: Request) -> Dashboard:
    """The :class:`Dashboard` of the app serving ``request`` (set by ``create_app``)."""
    return request.app.state.dashboard


async def _dashboard_dependency(request: Request) -> Dashboard:
    # async: FastAPI would run a plain function in its thread pool, one more hop per request.
    return dashboard_of(request)


#: A route parameter that FastAPI fills with the app's :class:`Dashboard`.
DashboardDep = Annotated[Dashboard, Depends(_dashboard_dependency)]
