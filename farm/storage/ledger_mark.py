"""Which ledger an output root belongs to: ``.farm/ledger.json`` in the root.

Two ledgers (two Redis servers, or one restarted empty) pointed at one output root
would each plan the same videos under the same names and render over each other's
work, and neither would know of the other's runs. So ``farm submit`` marks the root
with its ledger's id (``Ledger.ledger_id``, made once per ledger) and refuses a root
marked by another, naming it. A ledger that was wiped gets a new id: the operator
says so with ``--take-over-output-root``, and the re-submitted runs complete their
jobs from the videos already there (their manifests), rendering only what is missing.
A local run's ledger lives inside its root, so ``farm run`` needs no mark.
"""

from __future__ import annotations

from datetime import UTC, datetime

from pydantic import BaseModel, ConfigDict, ValidationError

from farm.errors import DataError, SettingsError
from farm.storage.output_root import OutputRoot
from farm.storage.paths import FARM_DIR

LEDGER_MARK_REL = f"{FARM_DIR}/ledger.json"


class LedgerMark(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    ledger_id: str
    #: The ledger's Redis as the submitter reached it (no password), for the message.
    redis: str
    claimed_at: str
    replaces: str | None = None  # the id of the ledger it took the root over from


def read_ledger_mark(root: OutputRoot) -> LedgerMark | None:
    if not root.exists(LEDGER_MARK_REL):
        return None
    try:
        return LedgerMark.model_validate_json(root.read_bytes(LEDGER_MARK_REL))
    except (ValidationError, ValueError) as exc:
        expected = "the output root's ledger mark (ledger_id, redis, claimed_at)"
        raise DataError(root.location_of(LEDGER_MARK_REL), None, expected, str(exc)) from exc


def claim_output_root(
    root: OutputRoot, ledger_id: str, redis: str, *, take_over: bool = False
) -> LedgerMark:
    """Mark ``root`` as this ledger's, or refuse (SettingsError) when another ledger's
    mark is there, unless ``take_over``; returns the mark in force."""
    mark = read_ledger_mark(root)
    if mark is not None and mark.ledger_id == ledger_id:
        return mark
    if mark is not None and not take_over:
        raise SettingsError(
            f"{root.location} is the output root of another ledger (id {mark.ledger_id}, at"
            f" {mark.redis}, since {mark.claimed_at}); this ledger ({redis}) is {ledger_id}."
            " Two ledgers would render over each other's videos: use another output root,"
            " or, if that ledger is gone for good (wiped, restarted empty), pass"
            " --take-over-output-root (its videos are kept and completed jobs reused)"
        )
    now = datetime.now(UTC).isoformat(timespec="seconds")
    new = LedgerMark(ledger_id=ledger_id, redis=redis, claimed_at=now,
                     replaces=mark.ledger_id if mark else None)  # fmt: skip
    data = (new.model_dump_json(indent=2) + "\n").encode()
    if mark is not None:  # taking over: the operator said the other ledger is gone
        root.write_bytes(LEDGER_MARK_REL, data)
    elif not root.create_bytes(LEDGER_MARK_REL, data):
        # Another ledger marked the root between the read and this write: decide
        # again against its mark (refused unless it is this ledger's, or taken over).
        return claim_output_root(root, ledger_id, redis, take_over=False)
    return new
