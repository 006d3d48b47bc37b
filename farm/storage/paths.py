"""Every path the farm derives from an output root, spelled once (ARCHITECTURE.md,
"The output root's own folder").
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from farm.contract import JobSpec
from farm.storage.layout import VideoKey, video_dir

FARM_DIR = ".farm"
LOGS_DIR = "logs"
WORK_DIR = "work"
REDIS_DIR = "redis"
REDIS_INFO = "redis.json"
TRACKS_DIR = "tracks"
OPERATOR_LOCK = "operator.lock"
#: ``farm job``'s scratch folder under its ``--out`` (a one-off job has no run).
JOB_WORK_DIR = ".work"
#: The start of an attempt's folder names: ``attempt<N>.<token>``.
ATTEMPT_PREFIX = "attempt"


def farm_dir(output_root: Path) -> Path:
    """The farm's own folder under a path output root."""
    return Path(output_root) / FARM_DIR


def redis_data_dir(output_root: Path) -> Path:
    """Where a local run's embedded Redis keeps its data."""
    return farm_dir(output_root) / REDIS_DIR


def redis_info_path(output_root: Path) -> Path:
    """The file that says how to reach a local run's live Redis (and who owns it)."""
    return farm_dir(output_root) / REDIS_INFO


def operator_lock_path(output_root: Path) -> Path:
    return farm_dir(output_root) / OPERATOR_LOCK


def log_rel(run: str, split: str, video: str, attempt: int) -> str:
    """Where one attempt's Blender log lives, relative to the output root."""
    return f"{FARM_DIR}/{LOGS_DIR}/{run}/{split}/{video}.attempt{attempt}.log"


def attempt_log_path(output_root: Path, run: str, split: str, video: str, attempt: int) -> Path:
    """One attempt's log under a path output root."""
    return Path(output_root) / log_rel(run, split, video, attempt)


def run_work_root(output_root: Path | str, run: str) -> Path:
    """Per-attempt scratch space of a run (Blender renders, logs): under a path output
    root; on this machine's temporary disk for an object store (workers there normally
    name their own with ``--work-dir``)."""
    if isinstance(output_root, Path):
        return output_root / FARM_DIR / WORK_DIR / run
    return Path(tempfile.gettempdir()) / "blanketgen-farm" / WORK_DIR / run


def worker_run_root(work_dir: Path, run: str) -> Path:
    """A run's scratch space under a worker's own ``--work-dir`` (``run`` is a checked
    relative name: the worker's folders of one run never reach another's)."""
    return Path(work_dir) / run


def attempt_name(attempt: int, token: str) -> str:
    """``attempt<N>.<token>``: one attempt's folders are named by its number and its
    fencing token, so an attempt never shares a folder with one that died mid-way."""
    return f"{ATTEMPT_PREFIX}{attempt}.{token}"


def attempt_staging_glob(video: str) -> str:
    """The glob that matches the staging folders of every attempt of ``video``
    (``<video>.attempt<N>.<token>``, :func:`farm.storage.layout.staging_dir` with
    :func:`attempt_name` as its token)."""
    return f"{video}.{ATTEMPT_PREFIX}*"


def attempt_dir_under(work_root: Path, split: str, video: str, attempt: int, token: str) -> Path:
    """One attempt's scratch folder under a run's work root (:func:`run_work_root`, or
    :func:`worker_run_root` for a worker with its own ``--work-dir``)."""
    return Path(work_root) / split / video / attempt_name(attempt, token)


def attempt_work_dir(
    output_root: Path | str, run: str, split: str, video: str, attempt: int, token: str
) -> Path:
    """The scratch folder of one attempt under the run's own work root (where Blender
    writes its renders): ``.farm/work/<run>/<split>/<video>/attempt<N>.<token>``."""
    return attempt_dir_under(run_work_root(output_root, run), split, video, attempt, token)


def cloth_track_rel(run: str, split: str, track: str) -> str:
    """Where a simulation's cloth track lives, relative to the output root (the run's
    work area: the render stage of every variant reads it, on any worker). The same
    name under a path root and under an object store's prefix, so a planned job names
    its track by this alone, whatever kind of root the run has."""
    return f"{FARM_DIR}/{TRACKS_DIR}/{run}/{split}/{track}.npz"


def cloth_track_path(output_root: Path, run: str, split: str, track: str) -> Path:
    """A simulation's cloth track under a path output root."""
    return Path(output_root) / cloth_track_rel(run, split, track)


def cloth_track_location(output_root: Path | str, run: str, split: str, track: str) -> Path | str:
    """A simulation's cloth track as a path under a path output root, a URL under an
    object-store root (what the ledger shows as the simulation's output)."""
    if isinstance(output_root, str):
        return f"{output_root.rstrip('/')}/{cloth_track_rel(run, split, track)}"
    return cloth_track_path(output_root, run, split, track)


def local_workers_log_dir(output_root: Path) -> Path:
    """``<out>/.farm/logs/workers/``: the logs of a local run's worker processes."""
    return farm_dir(output_root) / LOGS_DIR / "workers"


def scratch_staging_dir(scratch: Path, run: str, video: str, token: str) -> Path:
    """Where a worker stages a video for an object-store root, on its own disk: one
    folder per run (a worker may serve several runs), one per attempt."""
    return Path(scratch) / ".staging" / run / f"{video}.{token}"


def scratch_log_path(work_root: Path, rel: str) -> Path:
    """Where a worker writes a log on its own disk before uploading it to ``rel``."""
    return Path(work_root) / ".logs" / rel


def job_work_dir(out: Path, video: str, token: str) -> Path:
    """The scratch folder of one ``farm job`` (no run, no ledger)."""
    return Path(out) / JOB_WORK_DIR / f"{video}.{token}"


def video_location(output_root: Path | str, split: str, sequence: str, video: str) -> Path | str:
    """``<out>/<split>/<sequence>/<video>`` (the design's output layout); a URL under an
    object-store root."""
    if isinstance(output_root, str):
        return f"{output_root.rstrip('/')}/{VideoKey(split, sequence, video).rel}"
    return video_dir(output_root, split, sequence, video)


def run_roots_rel(run: str) -> str:
    """Where a run's roots (its dataset root and SMPL folder) are recorded, once per
    run: its videos' manifests hold paths relative to them."""
    return f"{FARM_DIR}/runs/{run}/roots.json"


def spec_relative_to_roots(spec: JobSpec) -> JobSpec:
    """The spec as a finished video records it: the dataset root, the SMPL folder and
    the work folder are ``.`` (the run's roots, :func:`run_roots_rel`) and the cloth
    track is its key in the output root, so a manifest names no folder of the machine
    that made it."""
    update: dict[str, Path] = {p: Path(".") for p in ("dataset_root", "smpl_dir", "output_dir")}
    if spec.cloth_track is not None:
        update["cloth_track"] = Path(cloth_track_rel(spec.run, spec.split, spec.track_name))
    return spec.model_copy(update=update)
