"""Checks of a run's inputs before anything is planned: the SMPL models it needs.

A job finds its subject's model in the run's SMPL folder only once Blender has started
(seconds per job, and every job of a run with the same missing file), so planning asks
first: each gender the planned sequences' subjects have (a job evaluates every subject
of its sequence) must have a model file that loads, with the worker's rule for the
neutral model (:data:`NEUTRAL_FALLBACK`). Each file is read once, however many jobs
need it. A missing or unusable model is a usage error naming the file and the folder;
a malformed sequence is not checked here, it is the plan's bad sequence (its own job
fails with the reader's message while the rest of the run goes on).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from farm.errors import DataError, SettingsError

#: Whether a missing gendered model may be replaced by the neutral one: the worker's
#: rule (``farm.scene.job_inputs.prepare_job_inputs`` is called without the fallback).
NEUTRAL_FALLBACK = False


class SmplModelError(SettingsError):
    """A model the run needs is missing from the SMPL folder or cannot be read."""


def _users(who: Sequence[str]) -> str:
    shown = ", ".join(who[:3])
    more = f" and {len(who) - 3} more" if len(who) > 3 else ""
    return f"needed by {shown}{more}"


def check_smpl_models(
    smpl_dir: Path,
    needs: Mapping[str, Sequence[str]],
    *,
    neutral_fallback: bool = NEUTRAL_FALLBACK,
) -> dict[str, Path]:
    """The model file of each gender in ``needs`` (gender -> who needs it, e.g.
    ``train/seq subject 0``), each found and loaded once; raises
    :class:`SmplModelError` naming the folder and the missing or bad file."""
    from farm.dataset.smpl_model import find_smpl_model, load_smpl_model, model_file_names

    found: dict[str, Path] = {}
    loaded: set[Path] = set()
    problems: list[str] = []
    for gender in sorted(needs):
        who = needs[gender]
        try:
            path = find_smpl_model(smpl_dir, gender, neutral_fallback=neutral_fallback)
        except DataError:
            names = model_file_names(gender)
            problems.append(
                f"no {gender} SMPL model file {names[0]} (or {', '.join(names[1:3])}, ...;"
                f" also under smpl/), {_users(who)}"
            )
            continue
        if path not in loaded:
            try:
                load_smpl_model(path)
            except DataError as exc:
                problems.append(
                    f"the {gender} SMPL model {path.name} cannot be used ({exc}), {_users(who)}"
                )
                continue
            loaded.add(path)
        found[gender] = path
    if problems:
        raise SmplModelError(f"--smpl {smpl_dir}: " + "; ".join(problems))
    return found


def check_job_inputs(
    dataset_root: Path, smpl_dir: Path, split: str, sequence: str, subject: int, start: int
) -> None:
    """What one job (``farm job``) reads, checked before Blender starts: its sequence
    file (the validating reader), its subject and start frame, the image of its first
    frame and the SMPL model of every subject of the sequence (each gender's once).
    Raises :class:`~farm.errors.DataError` or :class:`SmplModelError`."""
    from farm.dataset.threedpw import image_path, load_sequence, sequence_path

    path = sequence_path(dataset_root, split, sequence)
    seq = load_sequence(path, split, dataset_root=dataset_root, check_images=False)
    n = len(seq.subjects)
    if not 0 <= subject < n:
        raise DataError(path, "subject", f"a subject index in 0..{n - 1}", str(subject))
    if not 0 <= start < seq.n_frames:
        raise DataError(path, "start_frame", f"a start frame in 0..{seq.n_frames - 1}", str(start))
    first = image_path(dataset_root, sequence, start)
    if not first.is_file():
        raise DataError(first, None, f"the image of the job's first frame ({start})", "missing")
    needs: dict[str, list[str]] = {}
    for s in seq.subjects:
        needs.setdefault(s.gender, []).append(f"{split}/{sequence} subject {s.index}")
    check_smpl_models(smpl_dir, needs)


__all__ = ["NEUTRAL_FALLBACK", "SmplModelError", "check_job_inputs", "check_smpl_models"]
