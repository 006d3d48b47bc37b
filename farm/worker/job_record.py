"""Reading a job's ledger record before anything is done with it, and what happens
when it does not parse.

A record can be unreadable: a truncated ``spec``, corrupt run settings, or a field this
worker does not know. Left to raise inside the task, such a job stays ``queued`` with
no reason, the maintenance re-publishes it every few seconds and the run never ends.
So every part a job needs is parsed here first (the hash, the spec, the run's
settings); when one fails, the job is claimed and failed once as ``bad_input``, with
the part and the field named, and the run goes on.

A record written by a newer farm meets an older worker: the contract models forbid
unknown fields (:mod:`farm.contract.model`: two versions must not disagree quietly
about what a job renders), so the worker refuses it, says which field it does not know
and that the worker is older than the submitter; after upgrading the workers,
``farm requeue`` runs the job again.
"""

from __future__ import annotations

import logging
import uuid
from collections.abc import Callable

from pydantic import ValidationError

from farm import __version__
from farm.contract import FailureClass
from farm.scheduler.ledger import JobRecord, Ledger
from farm.scheduler.plan import RunSettings
from farm.worker.job_outcome import JobOutcome, Outcome

log = logging.getLogger("farm.worker")


class UnreadableRecord(Exception):
    """The job's record (or its run's settings) does not parse; ``str()`` says where."""

    def __init__(self, job_id: str, run: str | None, reason: str):
        super().__init__(reason)
        self.job_id, self.run, self.reason = job_id, run, reason


def describe_validation(part: str, exc: ValidationError) -> str:
    """``exc`` as one line naming the part of the record and each field at fault."""
    problems = []
    newer = False
    for err in exc.errors()[:5]:
        loc = ".".join(str(p) for p in err.get("loc", ())) or "(the whole value)"
        if err.get("type") == "extra_forbidden":
            newer = True
            problems.append(f"unknown field {loc!r}")
        elif err.get("type") == "json_invalid":
            problems.append(f"not valid JSON ({err.get('msg', '')}; truncated?)")
        else:
            problems.append(f"field {loc!r}: {err.get('msg', 'invalid')}")
    more = f" (and {exc.error_count() - 5} more)" if exc.error_count() > 5 else ""
    text = f"the ledger's {part} does not parse: {'; '.join(problems)}{more}"
    if newer:
        text += (
            f". It was written by a newer blanketgen-farm than this worker's {__version__}:"
            " upgrade the workers, then `farm requeue` the job"
        )
    return text


def read_record(
    led: Ledger, job_id: str, run_settings: Callable[[str], RunSettings]
) -> JobRecord | None:
    """The job's record with its spec and its run's settings parsed, None if the job is
    not in the ledger; raises :class:`UnreadableRecord` naming what does not parse."""
    try:
        rec = led.job(job_id)
    except (KeyError, ValueError, TypeError) as exc:
        run = job_id.split("/", 1)[0]  # a job id is run/split/video
        raise UnreadableRecord(
            job_id, run, f"the ledger's job record does not parse: {_short(exc)}"
        ) from exc
    if rec is None:
        return None
    try:
        rec.spec  # noqa: B018 - parsed here once, so that a broken spec fails the job
    except ValidationError as exc:
        raise UnreadableRecord(job_id, rec.run, describe_validation("job spec", exc)) from exc
    try:
        run_settings(rec.run)
    except ValidationError as exc:
        reason = describe_validation(f"settings of run {rec.run!r}", exc)
        raise UnreadableRecord(job_id, rec.run, reason) from exc
    except LookupError as exc:  # the run's settings are gone
        raise UnreadableRecord(job_id, rec.run, str(exc)) from exc
    return rec


def fail_unreadable(led: Ledger, bad: UnreadableRecord, owner: str) -> JobOutcome:
    """Fail the job once as ``bad_input`` with the reason (claimed first, as every
    transition needs an owner); a job another worker holds, or one already ended, is
    left as it is."""
    log.error("job %s: %s", bad.job_id, bad.reason)
    token = uuid.uuid4().hex
    claim = led.claim(bad.job_id, owner, token)
    if not claim.ok:
        return JobOutcome(bad.job_id, Outcome.DROPPED, f"unreadable, {claim.reason}")
    state = led.fail(bad.job_id, token, FailureClass.BAD_INPUT, bad.reason, final=True)
    return JobOutcome(bad.job_id, Outcome.FAILED, bad.reason if state else "stale")


def _short(exc: BaseException) -> str:
    if isinstance(exc, KeyError) and exc.args:
        return f"field {exc.args[0]!r} is missing"
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return text[:300]
