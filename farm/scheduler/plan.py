"""Planning a run: the jobs of a dataset root, and the 48-frame follow-up rule.

A job is one subject from one start frame, at the start of every stretch of valid
camera poses (and every ``window`` frames inside long ones). A video that stops early
at ``f`` is followed at ``max(f, start + 48)``, the paper's rule (:func:`next_start`,
applied by the worker through :func:`follow_up_job`). Ids and seeds are functions of
the job's place, so planning twice adds nothing (ARCHITECTURE.md, "Planning").
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from farm import __version__
from farm.contract import (
    MIN_RESTART_GAP,
    SPLITS,
    DeviceSettings,
    Diagnostics,
    JobSpec,
    JobStage,
    RenderProfile,
    SceneSettings,
    derive_seed,
    video_name,
)
from farm.errors import DataError
from farm.scheduler.inputs import check_smpl_models
from farm.storage.paths import (
    cloth_track_location,
    cloth_track_rel,
    run_work_root,
    video_location,
)
from farm.storage.roots import OutputLocation

#: The run's input roots: where its jobs read the dataset and the SMPL models. Not part
#: of the run's identity (:meth:`RunSettings.comparable`): a re-submission with others
#: relocates the run's unfinished jobs (``Ledger.relocate_run``).
ROOT_FIELDS: tuple[str, ...] = ("dataset_root", "smpl_dir")


class RunSettings(BaseModel):
    """A run: its name and everything its jobs share, recorded once in the ledger."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    dataset_root: Path
    smpl_dir: Path
    output_root: OutputLocation = Field(
        description="A path (local or shared filesystem) or an object-store URL (s3://...)."
    )
    splits: tuple[str, ...] | None = Field(None, description="None: every split present.")
    sequences: tuple[str, ...] | None = Field(None, description="None: every sequence.")
    window: int | None = Field(
        None, ge=1, description="Cut stretches of valid frames into windows of this many frames."
    )
    frame_limit: int | None = Field(
        None, ge=1, description="At most this many output frames per video (tests, previews)."
    )
    min_segment_frames: int = Field(
        1, ge=1, description="Stretches of valid frames shorter than this get no job."
    )
    profile: RenderProfile = RenderProfile()
    scene: SceneSettings = SceneSettings()
    diagnostics: Diagnostics = Diagnostics()
    split_stages: bool = Field(
        False,
        description="Simulate on one job (CPU), render on others (GPU); implied by variants > 1.",
    )
    variants: int = Field(
        1, ge=1, le=16, description="Videos rendered from each simulation, each its own colour."
    )
    farm_version: str = __version__

    @property
    def split(self) -> bool:
        """Whether the run's videos are simulated and rendered by separate jobs."""
        return self.split_stages or self.variants > 1

    def comparable(self) -> dict[str, object]:
        """What must match for a re-submission to be "the same run": everything but the
        farm's version and the roots (:data:`ROOT_FIELDS`), which say where the inputs
        are read, not what the videos are; other roots relocate the run."""
        return self.model_dump(mode="json", exclude={"farm_version", *ROOT_FIELDS})

    def roots(self) -> dict[str, Path]:
        """The run's dataset root and SMPL folder."""
        return {f: getattr(self, f) for f in ROOT_FIELDS}

    def work_root(self) -> Path:
        """Per-attempt scratch space of this run (:func:`farm.storage.paths.run_work_root`)."""
        return run_work_root(self.output_root, self.name)


@dataclass(frozen=True)
class PlannedJob:
    """One job as planned: its spec, its segment and where its video will be."""

    spec: JobSpec
    segment_end: int  # exclusive: the job renders before it, follow-ups start before it
    sequence_frames: int
    output: Path | str  # the final video directory (a URL under an object-store root)
    plan_error: str | None = None  # set for a sequence that could not be read
    previous: str | None = None  # the job whose early stop created this one

    @property
    def video(self) -> str:
        """The ledger's name of what the job makes: its video, or ``<video>.sim`` for
        the simulation that its variants are rendered from."""
        s = self.spec
        return f"{s.track_name}{SIM_SUFFIX}" if s.stage is JobStage.SIMULATE else s.video_name

    @property
    def job_id(self) -> str:
        return f"{self.spec.run}/{self.spec.split}/{self.video}"

    @property
    def frames_expected(self) -> int:
        """Output frames if nothing stops the video early (a simulation's: none, its
        frames are counted by the videos rendered from it)."""
        if self.spec.stage is JobStage.SIMULATE:
            return 0
        n = self.segment_end - self.spec.start_frame
        if self.spec.frame_limit is not None:
            n = min(n, self.spec.frame_limit)
        return max(n, 0)


@dataclass
class Plan:
    run: RunSettings
    jobs: list[PlannedJob] = field(default_factory=list)
    tracks: int = 0
    sequences: int = 0
    bad_sequences: list[tuple[str, str, str]] = field(default_factory=list)  # split, seq, why


#: The ledger's name of a simulation job is its video's with this suffix.
SIM_SUFFIX = ".sim"


def is_simulation(job_id: str) -> bool:
    """Whether a job id names a simulation job (see :attr:`PlannedJob.video`)."""
    return job_id.endswith(SIM_SUFFIX)


def job_id(run: str, split: str, sequence: str, subject: int, start_frame: int) -> str:
    """Deterministic job id: ``<run>/<split>/<sequence>_s<subject>_f<start:05d>``."""
    return f"{run}/{split}/{video_name(sequence, subject, start_frame)}"


#: Where a planned video goes (a parameter of :func:`make_job`, for tests).
default_video_dir = video_location


# -- the pure rules -------------------------------------------------------------------


def valid_stretches(valid: Sequence[bool] | np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs of true values as half-open ``(start, end)`` frame ranges."""
    v = np.asarray(valid, dtype=bool)
    if v.ndim != 1:
        raise ValueError(f"valid must be one-dimensional, got shape {v.shape}")
    if v.size == 0:
        return []
    edges = np.diff(np.concatenate([[0], v.astype(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1)
    return [(int(a), int(b)) for a, b in zip(starts, ends, strict=True)]


def segments(
    valid: Sequence[bool] | np.ndarray, *, window: int | None = None, min_frames: int = 1
) -> list[tuple[int, int]]:
    """Stretches of valid frames, cut into windows of ``window`` frames if given."""
    out: list[tuple[int, int]] = []
    for a, b in valid_stretches(valid):
        if b - a < min_frames:
            continue
        if window is None:
            out.append((a, b))
            continue
        for s in range(a, b, window):
            e = min(s + window, b)
            if e - s >= min_frames or s == a:
                out.append((s, e))
            else:  # a short tail joins the previous window
                out[-1] = (out[-1][0], e)
    return out


def next_start(
    start: int,
    stop_frame: int | None,
    segment_end: int,
    valid: Sequence[bool] | np.ndarray | None = None,
) -> int | None:
    """The 48-frame rule: where a subject's next video starts, or None.

    ``stop_frame`` is the first frame not in the stopped video (None: it ran to the
    end). The next start is ``max(stop_frame, start + 48)``, moved forward to the next
    valid frame if ``valid`` (indexed by frame) is given; None at or past
    ``segment_end`` (the end of the stretch, window or sequence).
    """
    if stop_frame is None:
        return None
    if stop_frame < start:
        raise ValueError(f"stop frame {stop_frame} is before the video's start {start}")
    candidate = max(stop_frame, start + MIN_RESTART_GAP)
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        upto = min(segment_end, v.size)
        if candidate >= upto:
            return None
        hits = np.flatnonzero(v[candidate:upto])
        if hits.size == 0:
            return None
        candidate += int(hits[0])
    return candidate if candidate < segment_end else None


def job_frame_limit(
    run: RunSettings, start: int, segment_end: int, sequence_frames: int
) -> int | None:
    """The spec's frame limit: the run's limit, and the segment's end when it is not the
    sequence's end (a window, or the frame before an invalid camera pose)."""
    limits = []
    if run.frame_limit is not None:
        limits.append(run.frame_limit)
    if segment_end < sequence_frames:
        limits.append(segment_end - start)
    return min(limits) if limits else None


def make_job(
    run: RunSettings,
    split: str,
    sequence: str,
    subject: int,
    start: int,
    segment_end: int,
    sequence_frames: int,
    *,
    plan_error: str | None = None,
    previous: str | None = None,
    video_dir: Callable[[Path | str, str, str, str], Path | str] = default_video_dir,
    seed: int | None = None,
    device: DeviceSettings | None = None,
    output_dir: Path | None = None,
) -> PlannedJob:
    """One job of ``run``. ``seed``, ``device`` and ``output_dir`` are for a job run by
    hand (``farm job``: a chosen seed, this machine's device, its own scratch folder);
    a planned job derives its seed, leaves the device to its worker and works under the
    run's work root."""
    name = video_name(sequence, subject, start)
    stage: dict[str, object] = {}
    if run.split:
        stage = {
            "stage": JobStage.SIMULATE,
            # Relative to the output root, whatever its kind (see the module doc).
            "cloth_track": Path(cloth_track_rel(run.name, split, name)),
        }
    spec = JobSpec(
        run=run.name,
        dataset_root=run.dataset_root,
        smpl_dir=run.smpl_dir,
        split=split,
        sequence=sequence,
        subject=subject,
        start_frame=start,
        frame_limit=job_frame_limit(run, start, segment_end, sequence_frames),
        seed=derive_seed(run.name, split, sequence, subject, start) if seed is None else seed,
        profile=run.profile,
        scene=run.scene,
        diagnostics=run.diagnostics,
        device=DeviceSettings() if device is None else device,
        output_dir=run.work_root() / split / name if output_dir is None else output_dir,
        **stage,
    )
    if spec.stage is JobStage.SIMULATE:
        output = cloth_track_location(run.output_root, run.name, split, name)
    else:
        output = video_dir(run.output_root, split, sequence, name)
    return PlannedJob(
        spec=spec,
        segment_end=segment_end,
        sequence_frames=sequence_frames,
        output=output,
        plan_error=plan_error,
        previous=previous,
    )


def render_jobs(
    run: RunSettings,
    simulation: JobSpec,
    *,
    frames: int,
    segment_end: int,
    sequence_frames: int,
    previous: str,
    video_dir: Callable[[Path | str, str, str, str], Path | str] = default_video_dir,
) -> list[PlannedJob]:
    """The render jobs of a finished simulation: one per variant of the run, each with
    the variant's seed (its colour) and video name, reading the simulation's track; the
    frame limit is the ``frames`` the track holds, so each expects what it will make."""
    assert simulation.cloth_track is not None  # a simulation's spec has one
    out = []
    for k in range(run.variants):
        spec = simulation.for_stage(JobStage.RENDER, simulation.cloth_track, k).model_copy(
            update={"frame_limit": frames}
        )
        out.append(
            PlannedJob(
                spec=spec,
                segment_end=segment_end,
                sequence_frames=sequence_frames,
                output=video_dir(run.output_root, spec.split, spec.sequence, spec.video_name),
                previous=previous,
            )
        )
    return out


def plan_track(
    run: RunSettings, split: str, sequence: str, subject: int, valid: Sequence[bool] | np.ndarray
) -> list[PlannedJob]:
    """The planned jobs of one subject track: one per segment of valid frames."""
    n = len(valid)
    return [
        make_job(run, split, sequence, subject, a, b, n)
        for a, b in segments(valid, window=run.window, min_frames=run.min_segment_frames)
    ]


def follow_up_job(
    run: RunSettings,
    spec: JobSpec,
    *,
    stop_frame: int | None,
    segment_end: int,
    sequence_frames: int,
    previous: str,
) -> PlannedJob | None:
    """The subject's next job after a video stopped at ``stop_frame`` (or None)."""
    start = next_start(spec.start_frame, stop_frame, segment_end)
    if start is None:
        return None
    return make_job(
        run,
        spec.split,
        spec.sequence,
        spec.subject,
        start,
        segment_end,
        sequence_frames,
        previous=previous,
    )


# -- reading a dataset root -------------------------------------------------------------


@dataclass(frozen=True)
class TrackValidity:
    """What planning needs from one sequence file: its length and who is valid when."""

    n_frames: int
    valid: tuple[np.ndarray, ...]  # one bool array per subject
    genders: tuple[str, ...] = ()  # one SMPL model gender per subject (empty: not known)


SequenceReader = Callable[[Path], TrackValidity]
SequenceFinder = Callable[[Path, Sequence[str] | None], Iterable[tuple[str, str, Path]]]
#: Checks the SMPL folder for the models the plan needs (gender -> who needs it).
ModelCheck = Callable[[Path, Mapping[str, Sequence[str]]], object]


def read_track_validity(path: Path) -> TrackValidity:
    """Read one 3DPW sequence file with the project's validating reader.

    Frame numbers are indices into the sequence's 30 Hz arrays, and frame k is the image
    ``image_{k:05d}.jpg`` (``img_frame_ids`` indexes the 60 Hz poses, not the images);
    a job's start frame and stop frame are such indices.
    """
    from farm.dataset.threedpw import load_sequence

    seq = load_sequence(path)
    valid = tuple(np.asarray(s.campose_valid, dtype=bool) for s in seq.subjects)
    genders = tuple(s.gender for s in seq.subjects)
    return TrackValidity(n_frames=int(seq.n_frames), valid=valid, genders=genders)


def find_dataset_sequences(root: Path, splits: Sequence[str] | None) -> list[tuple[str, str, Path]]:
    """(split, sequence name, file) of every sequence file under a dataset root."""
    from farm.dataset.threedpw import find_sequences

    return list(find_sequences(root, tuple(splits) if splits else None))


def plan_run(
    run: RunSettings,
    *,
    finder: SequenceFinder = find_dataset_sequences,
    reader: SequenceReader = read_track_validity,
    models: ModelCheck | None = check_smpl_models,
) -> Plan:
    """Plan every job of a run.

    A sequence that cannot be read does not take the run down: it gets one placeholder
    job (subject 0, frame 0) carrying the reader's message, which fails as
    ``bad_input`` when a worker picks it up, while every other job runs. The SMPL
    models the planned sequences' subjects need are checked by ``models`` before the
    plan is returned (:func:`farm.scheduler.inputs.check_smpl_models`: a missing or
    unreadable model fails every job that needs it, so it is the caller's error,
    :class:`~farm.scheduler.inputs.SmplModelError`).
    """
    splits = run.splits
    if splits is not None:
        for s in splits:
            if s not in SPLITS:
                raise ValueError(f"unknown split {s!r}; expected some of {SPLITS}")
    plan = Plan(run=run)
    wanted = set(run.sequences) if run.sequences else None
    seen: set[str] = set()
    needs: dict[str, list[str]] = {}  # gender -> the subjects whose jobs need its model
    for split, name, path in finder(run.dataset_root, splits):
        if wanted is not None and name not in wanted:
            continue
        seen.add(name)
        plan.sequences += 1
        try:
            tv = reader(path)
        except DataError as e:
            plan.bad_sequences.append((split, name, str(e)))
            plan.jobs.append(make_job(run, split, name, 0, 0, 1, 1, plan_error=str(e)))
            continue
        planned = len(plan.jobs)
        for subject, valid in enumerate(tv.valid):
            plan.tracks += 1
            plan.jobs += plan_track(run, split, name, subject, valid)
        if len(plan.jobs) > planned:  # each job evaluates every subject of its sequence
            for subject, gender in enumerate(tv.genders):
                needs.setdefault(gender, []).append(f"{split}/{name} subject {subject}")
    if wanted is not None and wanted - seen:
        missing = sorted(wanted - seen)
        raise ValueError(
            f"sequences not found under {run.dataset_root / 'sequenceFiles'}"
            f"{' in splits ' + ', '.join(splits) if splits else ''}: {', '.join(missing)}"
        )
    if models is not None and needs:
        models(run.smpl_dir, needs)
    return plan


__all__ = [
    "ROOT_FIELDS",
    "Plan",
    "PlannedJob",
    "RunSettings",
    "TrackValidity",
    "follow_up_job",
    "job_frame_limit",
    "job_id",
    "make_job",
    "next_start",
    "plan_run",
    "plan_track",
    "segments",
    "valid_stretches",
]
