"""A job whose ledger record does not parse fails once, as ``bad_input`` with the field
named, and the rest of the run completes: a real Redis, a real ``farm worker``.

The records are broken the ways the ledger meets them: a truncated ``spec``, a spec
with a field this version does not know (what a newer submitter writes), and a run
whose settings are corrupt. Before, each such job stayed ``queued`` with no reason and
was re-delivered every few seconds, and its run never ended.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from farm_testing import SOLO, redis_and_worker, tiny_run, wait_for
from farm_testing import submit as submit_run_on

from farm.broker.embedded_redis import EmbeddedRedis
from farm.contract import FailureClass
from farm.sample import SampleInfo
from farm.scheduler.ledger import JobState, Ledger

pytestmark = [pytest.mark.redis, pytest.mark.blender]

PAIR = "courtyard_pair_00"


def _runs(sample: SampleInfo, out: Path) -> tuple[object, object]:
    good = tiny_run("mixed", sample.dataset_root, sample.smpl_dir, out / "mixed",
                    frame_limit=2, sequences=(SOLO, PAIR))  # fmt: skip
    bad = tiny_run("badrun", sample.dataset_root, sample.smpl_dir, out / "badrun",
                   frame_limit=2, sequences=(SOLO,))  # fmt: skip
    return good, bad


def test_unreadable_records_fail_once_and_the_run_completes(
    sample60: SampleInfo, tmp_path: Path
) -> None:
    good, bad = _runs(sample60, tmp_path / "out")
    broken: dict[str, list[str]] = {}

    def break_records(srv: EmbeddedRedis, led: Ledger) -> None:
        """Submitted, then broken, before any worker can take them."""
        submit_run_on(srv.url, good)  # type: ignore[arg-type]
        submit_run_on(srv.url, bad)  # type: ignore[arg-type]
        ids = sorted(i for i, _ in led.state_members("mixed", JobState.QUEUED))
        assert len(ids) >= 3, ids
        r = srv.client()
        spec = r.hget(led._job_key(ids[0]), "spec")
        r.hset(led._job_key(ids[0]), "spec", spec[: len(spec) // 2])
        doc = json.loads(r.hget(led._job_key(ids[1]), "spec"))
        doc["scene"]["cloth"]["fabric_weave"] = "twill"  # a field of a newer version
        r.hset(led._job_key(ids[1]), "spec", json.dumps(doc))
        r.hset(led._run_key("badrun"), "settings", '{"name": "badrun", "profile": {"max_sampl')
        broken.update(ids=ids, bad=[i for i, _ in led.state_members("badrun", JobState.QUEUED)])

    with redis_and_worker(tmp_path, "unreadable-w", before_worker=break_records) as (
        srv, led, w,
    ):  # fmt: skip
        ids, bad_ids = broken["ids"], broken["bad"]
        assert bad_ids
        truncated, newer = ids[0], ids[1]
        all_ids = [*ids, *bad_ids]
        wait_for(
            lambda: all((rec := led.job(i)) is not None and rec.terminal for i in all_ids),
            180,
            f"every job to end (log {w.log_path})",
        )
        records = {i: led.job(i) for i in all_ids}
        attempts = {i: len(led.attempts(i)) for i in (truncated, newer, *bad_ids)}
        alive = w.proc.poll() is None
    log = Path(w.log_path).read_text(errors="replace")
    assert alive, log[-3000:]
    for i, rec in records.items():
        assert rec is not None
        if i in (truncated, newer, *bad_ids):
            assert rec.state is JobState.FAILED, (i, rec.state, log[-3000:])
            assert rec.failure_class == FailureClass.BAD_INPUT.value, rec
            assert attempts[i] == 1, (i, attempts[i])  # once, not re-delivered forever
        else:
            assert rec.state is JobState.SUCCEEDED, (i, rec.state, rec.message)
    assert "job spec does not parse" in records[truncated].message  # type: ignore[union-attr]
    assert "JSON" in records[truncated].message  # type: ignore[union-attr]
    newer_msg = records[newer].message  # type: ignore[union-attr]
    assert "unknown field 'scene.cloth.fabric_weave'" in newer_msg, newer_msg
    assert "newer blanketgen-farm" in newer_msg and "farm requeue" in newer_msg
    for i in bad_ids:
        assert "settings of run 'badrun' does not parse" in records[i].message  # type: ignore[union-attr]


def test_a_newer_fields_message_names_the_field_and_the_remedy() -> None:
    """The same reason text without Redis: a nested unknown field and a bad value."""
    from pydantic import ValidationError

    from farm.contract import JobSpec
    from farm.worker.job_record import describe_validation

    with pytest.raises(ValidationError) as info:
        JobSpec.model_validate_json('{"schema_version": 2, "sequence": 3}')
    text = describe_validation("job spec", info.value)
    assert text.startswith("the ledger's job spec does not parse: ")
    assert "field 'schema_version'" in text and "field 'sequence'" in text
    assert "more)" in text or text.count("field") >= 2
