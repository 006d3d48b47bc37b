"""Which videos a person excluded (and which jobs failed), from the ledger or a file.

The exporter also works without a ledger (a copied output root, a ledger that is
gone), so the same verdicts can come from a JSON file (ARCHITECTURE.md, "File
formats"); both sources give the same :class:`Verdict` objects.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

from farm.errors import DataError

FORMAT = "blanketgen-exclusions"
STATES = ("excluded", "failed")


@dataclass(frozen=True)
class Verdict:
    """A decision about one video that keeps it out of the export."""

    state: Literal["excluded", "failed"]
    reason: str
    note: str = ""


def video_key(split: str, video: str) -> str:
    return f"{split}/{video}"


class ExclusionSource(Protocol):
    """Anything that can say which videos are excluded or failed."""

    description: str

    def verdicts(self) -> dict[str, Verdict]:
        """``<split>/<video>`` -> verdict, for every excluded or failed video."""
        ...


class NoExclusions:
    description = "none (manifests only)"

    def verdicts(self) -> dict[str, Verdict]:
        return {}


class JsonExclusions:
    """Exclusions from a JSON file (module doc for the format)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.description = f"file {self.path}"

    def verdicts(self) -> dict[str, Verdict]:
        try:
            doc = json.loads(self.path.read_text())
        except FileNotFoundError:
            raise DataError(self.path, None, "an exclusions file", "no such file") from None
        except json.JSONDecodeError as exc:
            raise DataError(self.path, None, "valid JSON", str(exc)) from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
            raise DataError(self.path, "format", repr(FORMAT), repr(got))
        videos = doc.get("videos")
        if not isinstance(videos, dict):
            raise DataError(self.path, "videos", "an object keyed by <split>/<video>")
        out: dict[str, Verdict] = {}
        for key, entry in videos.items():
            where = f"videos.{key}"
            if key.count("/") != 1:
                raise DataError(self.path, where, "a key of the form <split>/<video>", repr(key))
            if isinstance(entry, str):
                entry = {"reason": entry}
            if not isinstance(entry, dict):
                raise DataError(self.path, where, "an object with state, reason, note")
            state = entry.get("state", "excluded")
            if state not in STATES:
                raise DataError(self.path, f"{where}.state", f"one of {STATES}", repr(state))
            reason = entry.get("reason", "unspecified")
            note = entry.get("note", "")
            if not isinstance(reason, str) or not isinstance(note, str):
                raise DataError(self.path, where, "reason and note as strings")
            out[key] = Verdict(state=state, reason=reason or "unspecified", note=note)
        return out


def write_exclusions(path: Path, verdicts: dict[str, Verdict]) -> None:
    """Write an exclusions file (e.g. a ledger's decisions, to export elsewhere)."""
    doc = {
        "format": FORMAT,
        "version": 1,
        "videos": {
            k: {"state": v.state, "reason": v.reason, "note": v.note}
            for k, v in sorted(verdicts.items())
        },
    }
    Path(path).write_text(json.dumps(doc, indent=2))


class LedgerExclusions:
    """The ledger's excluded and failed jobs of one run (adapter over
    :class:`farm.scheduler.ledger.Ledger`). The exclusions come from the run's
    operator-only records (:meth:`Ledger.exclusions`), not from the jobs' states, which
    workers write: a worker's password cannot take a video out of the dataset."""

    def __init__(self, ledger, run: str, where: str = "ledger"):  # noqa: ANN001 - Ledger
        self.ledger = ledger
        self.run = run
        self.description = f"{where}, run {run!r}"

    def verdicts(self) -> dict[str, Verdict]:
        from farm.scheduler.ledger import JobState

        out: dict[str, Verdict] = {}
        excluded = self.ledger.exclusions(self.run)
        ids = [i for i in self.ledger.iter_jobs(self.run, JobState.FAILED) if i not in excluded]
        for start in range(0, len(ids), 1000):
            for rec in self.ledger.jobs(ids[start : start + 1000]):
                if rec.state is JobState.FAILED:  # else: left the state while we paged
                    out[video_key(rec.split, rec.video)] = Verdict(
                        "failed", rec.failure_class or "unknown", rec.message
                    )
        for x in excluded.values():
            out[video_key(x.split, x.video)] = Verdict("excluded", x.reason, x.note)
        return out
