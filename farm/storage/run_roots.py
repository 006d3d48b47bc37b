"""A run's roots, recorded once per run in its output root: the dataset root and the
SMPL folder that its videos' manifests are relative to (a published dataset names no
folder of the machine that made it)."""

from __future__ import annotations

import json
from pathlib import Path

from pydantic import BaseModel, ConfigDict, ValidationError

from farm.contract import JobSpec
from farm.errors import DataError
from farm.storage.output_root import OutputRoot
from farm.storage.paths import run_roots_rel


class RunRoots(BaseModel):
    """``.farm/runs/<run>/roots.json``: where the run read its inputs."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    run: str
    dataset_root: str
    smpl_dir: str


def record_run_roots(root: OutputRoot, spec: JobSpec) -> None:
    """Record the run's roots in the output root unless they are there (the first
    video the run promotes writes them; every job of a run has the same)."""
    rel = run_roots_rel(spec.run)
    if not root.exists(rel):
        roots = RunRoots(run=spec.run, dataset_root=str(spec.dataset_root),
                         smpl_dir=str(spec.smpl_dir))  # fmt: skip
        root.write_bytes(rel, (roots.model_dump_json(indent=2) + "\n").encode())


def relocate_run_roots(root: OutputRoot, run: str, dataset_root: Path, smpl_dir: Path) -> bool:
    """Rewrite a run's recorded roots after the run was relocated (its inputs moved);
    False when it recorded none yet (its next promoted video records the new ones)."""
    rel = run_roots_rel(run)
    if not root.exists(rel):
        return False
    roots = RunRoots(run=run, dataset_root=str(dataset_root), smpl_dir=str(smpl_dir))
    root.write_bytes(rel, (roots.model_dump_json(indent=2) + "\n").encode())
    return True


def read_run_roots(farm_out: Path, run: str) -> RunRoots | None:
    """The run's roots recorded under a local output root (or a mirror of one); None
    when the run recorded none."""
    path = Path(farm_out) / run_roots_rel(run)
    try:
        return RunRoots.model_validate(json.loads(path.read_text()))
    except FileNotFoundError:
        return None
    except (OSError, ValueError, ValidationError) as exc:
        expected = "a run's roots (run, dataset_root, smpl_dir)"
        raise DataError(path, None, expected, str(exc)) from exc
