"""Where one attempt works: the run's settings and output root, the attempt's work dir,
staging folder, log and spec, what earlier attempts of the job left behind, and the
cloth track a render reads (fetched into place and checked against its simulation's).
"""

from __future__ import annotations

import logging
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import redis

from farm.contract import JobResult, JobSpec, JobStage
from farm.errors import DataError
from farm.scene.cloth_track import read_track
from farm.scheduler.ledger import JobRecord, Ledger
from farm.scheduler.plan import RunSettings, is_simulation
from farm.settings import FarmSettings
from farm.storage.layout import VideoKey
from farm.storage.paths import (
    attempt_dir_under,
    attempt_name,
    attempt_staging_glob,
    log_rel,
    worker_run_root,
)
from farm.storage.roots import LocalRoot, OutputRoot, check_rel, open_root
from farm.worker.identity import WorkerIdentity
from farm.worker.lease import OwnedJob

log = logging.getLogger("farm.worker")


@dataclass(frozen=True)
class Workspace:
    """Where one attempt renders. Everything in it is named by the attempt's token, so
    an attempt never shares a work dir or staging folder with one that died mid-way."""

    work: Path  # Blender's work dir
    stage: Path  # the video is assembled here, then promoted
    rel_log: str  # the log's place in the output root
    log_path: Path  # the log while the attempt runs
    spec: JobSpec  # the planned spec, pointed at ``work``, its track and this device
    #: A stage job's cloth track relative to the output root; None for a combined job,
    #: and for a track planned as an absolute path (read and written where it says).
    track_rel: str | None = None


class RunPlaces:
    """The runs this worker has taken jobs of: their settings (from the ledger) and
    output roots, opened once each, and the local folders their jobs write into."""

    def __init__(self, ledger: Ledger, settings: FarmSettings, identity: WorkerIdentity):
        self.ledger, self.settings, self.identity = ledger, settings, identity
        self._runs: dict[str, RunSettings] = {}
        self._roots: dict[str, OutputRoot] = {}

    def run(self, name: str) -> RunSettings:
        if name not in self._runs:
            run = self.ledger.get_run(name)
            if run is None:
                raise LookupError(f"run {name!r} is not in the ledger")
            self._runs[name] = run
        return self._runs[name]

    def root(self, run: RunSettings) -> OutputRoot:
        if run.name not in self._roots:
            self._roots[run.name] = open_root(run.output_root, self.settings)
        return self._roots[run.name]

    def work_folders(self, run: RunSettings) -> list[Path]:
        """The local folders a job of ``run`` writes into on this worker."""
        root = self.root(run)
        folders = [self.identity.work_root or run.work_root()]
        if isinstance(root, LocalRoot):
            folders.append(root.path)
        return folders

    def owned_job(self, rec: JobRecord, token: str, attempt: int) -> OwnedJob:
        run = self.run(rec.run)
        root = self.root(run)
        key = VideoKey(rec.split, rec.sequence, rec.video)
        return OwnedJob(rec, token, attempt, run, root, key, root.video_location(key), rec.spec)

    def prepare(self, job: OwnedJob) -> Workspace:
        """This attempt's work dir, staging folder, log and spec, after removing what
        earlier attempts of the job left behind (a killed worker cannot clean up)."""
        rec = job.rec
        # Scoped by run, then by attempt: the stale-folder clean-ups below remove only
        # what dead attempts of this same job left, never another run's folders.
        if self.identity.work_root is not None:
            work_root = worker_run_root(self.identity.work_root, check_rel(rec.run))
        else:
            work_root = job.run.work_root()
        work = attempt_dir_under(work_root, rec.split, rec.video, job.attempt, job.token)
        stage = job.root.staging_dir(
            work_root, rec.run, rec.video, attempt_name(job.attempt, job.token)
        )
        remove_stale_staging(stage, rec.video)
        remove_stale_work(work)
        rel_log = log_rel(rec.run, rec.split, rec.video, job.attempt)
        log_path = job.root.local_log_path(work_root, rel_log)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        update: dict[str, Any] = {"output_dir": work, "device": self.identity.device_settings()}
        track_rel = None
        planned_track = job.planned.cloth_track
        if planned_track is not None:
            if planned_track.is_absolute():  # planned before tracks were named by key
                update["cloth_track"] = planned_track
            else:
                track_rel = check_rel(planned_track.as_posix())
                update["cloth_track"] = job.root.local_track_path(work, track_rel)
        spec = job.planned.model_copy(update=update)
        return Workspace(work, stage, rel_log, log_path, spec, track_rel)

    def unusable_track(self, job: OwnedJob, ws: Workspace) -> str | None:
        """Before a render: its cloth track where its Blender reads it (downloaded from
        an object store), and the one its simulation recorded. What is wrong with a
        track that is gone, or is not the simulation's, naming the track: the render
        fails for good, as rendering again cannot bring it back (its simulation
        succeeded, and is not run again). None: render. A store that cannot be read
        raises StorageError (retried)."""
        if job.planned.stage is not JobStage.RENDER:
            return None
        local = ws.spec.cloth_track
        assert local is not None  # a render's spec has one
        sim = job.rec.previous or "its simulation"
        where = track_location(job, ws)
        try:
            if ws.track_rel is not None:
                job.root.fetch_track(ws.track_rel, local)
            elif not local.is_file():
                raise FileNotFoundError(where)
        except FileNotFoundError:
            return (
                f"the cloth track {where} is not in the output root: {sim} wrote it and"
                " succeeded, so rendering again cannot help; restore the track and"
                " `farm requeue` this job, or simulate the video again"
            )
        expected = self._recorded_track_digest(job.rec)
        if expected is None:
            return None  # Blender's own read still checks the track's checksum
        try:
            _, digest = read_track(local)
        except DataError as exc:
            problem = str(exc)
        else:
            if digest == expected:
                return None
            problem = f"its digest {digest[:12]} is not the {expected[:12]} {sim} recorded"
        return (
            f"the cloth track {where} is not the one {sim} wrote: {problem};"
            " simulate the video again"
        )

    def _recorded_track_digest(self, rec: JobRecord) -> str | None:
        """The cloth track digest the render's simulation recorded when it completed;
        None when there is no such record (a render planned by hand, a ledger that
        cannot be read now): the render then relies on the track's own checksum."""
        if not rec.previous or not is_simulation(rec.previous):
            return None
        try:
            sim = self.ledger.job(rec.previous)
            if sim is None or not sim.result_json:
                return None
            return JobResult.model_validate_json(sim.result_json).cloth_track_sha256
        except (redis.RedisError, ValueError) as exc:
            log.warning("job %s: could not read its simulation's record: %s", rec.id, exc)
            return None


def track_location(job: OwnedJob, ws: Workspace) -> str:
    """The stage job's track as messages and the ledger name it: its place in the
    output root (a path, or a URL that holds its key), or the path it was planned at."""
    if ws.track_rel is not None:
        return job.root.location_of(ws.track_rel)
    return str(ws.spec.cloth_track)


def rmtree(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)


def remove_work_dir(work: Path) -> None:
    """The attempt's work dir, then the video's and the split's folders above it if
    that left them empty."""
    rmtree(work)
    for parent in (work.parent, work.parent.parent):
        try:
            parent.rmdir()  # only if empty
        except OSError:
            break


def remove_stale_work(work: Path) -> None:
    """Work dirs of earlier attempts of this job (a killed worker cannot clean up)."""
    if work.parent.is_dir():
        for p in work.parent.iterdir():
            if p != work and p.is_dir():
                rmtree(p)


def remove_stale_staging(keep: Path, video: str) -> None:
    """Earlier attempts of this job that died mid-way left their staging folders
    (``<video>.attempt<N>.<token>`` beside this attempt's, in the run's own folder:
    nothing of another run is ever in reach)."""
    parent = keep.parent
    if not parent.is_dir():
        return
    for p in parent.glob(attempt_staging_glob(video)):
        if p != keep and p.is_dir():
            remove_by_rename(p)
    for p in parent.glob(f"{_REMOVING}*"):  # what a clean-up killed half-way left
        rmtree(p)


_REMOVING = ".removing."


def remove_by_rename(folder: Path) -> None:
    """Remove ``folder`` after renaming it out of the way, never in place.

    Its owner may be alive after all (frozen past its lease, then resumed) and promote
    it by renaming it into the video's place at the same moment. A tree deleted in
    place would then go on being deleted through its open directory handles *after*
    the rename, inside the now visible video. Renamed first, only one of the two
    renames wins: the promotion (nothing is removed) or the clean-up (the late owner's
    rename finds nothing, and its ledger write is refused anyway)."""
    tomb = folder.with_name(f"{_REMOVING}{folder.name}.{uuid.uuid4().hex[:8]}")
    try:
        os.rename(folder, tomb)
    except FileNotFoundError:
        return  # promoted (or removed) meanwhile
    rmtree(tomb)
