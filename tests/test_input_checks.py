"""Input mistakes caught before a run costs anything: the SMPL models a plan needs, a
run relocated to corrected roots, a settings conflict in a few lines, ``farm requeue
--sequence`` names, and ``farm job``'s run options."""

from __future__ import annotations

import json
import shutil
import uuid
from pathlib import Path
from typing import Any

import pytest
import redis
from farm_testing import SOLO
from typer.testing import CliRunner

from farm.cli import app
from farm.cli.exit_codes import ExitCode
from farm.contract import FailureClass, JobSpec
from farm.scheduler.inputs import SmplModelError, check_smpl_models
from farm.scheduler.ledger import JobState, Ledger, LedgerError
from farm.scheduler.plan import RunSettings, make_job, plan_run
from farm.scheduler.submit import submit_run
from farm.settings import FarmSettings
from farm.storage.paths import run_roots_rel
from farm.storage.roots import LocalRoot
from farm.storage.run_roots import read_run_roots, record_run_roots

PAIR = "courtyard_pair_00"


def _run(sample: Any, smpl: Path, out: Path, name: str = "ic", **kw: Any) -> RunSettings:
    return RunSettings(
        name=name, dataset_root=sample.dataset_root, smpl_dir=smpl, output_root=out, **kw
    )


def _invoke(*args: str) -> Any:
    return CliRunner().invoke(app, list(args), env={"COLUMNS": "200"})


def _text(res: Any) -> str:
    return " ".join(res.output.split())


# -- the SMPL models a plan needs --------------------------------------------------------


def test_a_plan_needing_a_missing_model_is_refused_naming_file_and_folder(
    sample_root, tmp_path: Path
) -> None:
    empty = tmp_path / "smpl"
    empty.mkdir()
    with pytest.raises(SmplModelError) as exc:
        plan_run(_run(sample_root, empty, tmp_path / "out"))
    msg = str(exc.value)
    assert str(empty) in msg and "SMPL_" in msg and ".pkl" in msg
    assert "needed by" in msg and "subject" in msg
    # Only the genders the planned subjects have are asked for.
    only_male = tmp_path / "male"
    only_male.mkdir()
    shutil.copy(sample_root.smpl_dir / "SMPL_MALE.pkl", only_male)
    needs = {"male": ["train/x subject 0"]}
    assert check_smpl_models(only_male, needs) == {"male": only_male / "SMPL_MALE.pkl"}
    with pytest.raises(SmplModelError, match="no female SMPL model file SMPL_FEMALE.pkl"):
        check_smpl_models(only_male, {**needs, "female": ["train/x subject 1"]})


def test_an_unreadable_model_is_refused_and_each_model_is_loaded_once(
    sample_root, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    bad = tmp_path / "smpl"
    shutil.copytree(sample_root.smpl_dir, bad)
    (bad / "SMPL_FEMALE.pkl").write_bytes(b"not a pickle")
    with pytest.raises(SmplModelError, match=r"SMPL_FEMALE\.pkl cannot be used"):
        check_smpl_models(bad, {"female": ["test/seq subject 0"]})

    import farm.dataset.smpl_model as smpl_model

    loads: list[Path] = []
    real = smpl_model.load_smpl_model

    def counting(path: Path) -> Any:
        loads.append(Path(path))
        return real(path)

    monkeypatch.setattr(smpl_model, "load_smpl_model", counting)
    asked: dict[str, list[str]] = {}
    plan = plan_run(
        _run(sample_root, sample_root.smpl_dir, tmp_path / "out"),
        models=lambda d, n: asked.update(n) or check_smpl_models(d, n),
    )
    assert len(plan.jobs) > len(asked) >= 1
    assert len(loads) == len(set(loads)) == len(asked)  # once per gender, not per job


def test_a_malformed_sequence_still_fails_only_its_own_job(sample_root, tmp_path: Path) -> None:
    data = tmp_path / "3DPW"
    shutil.copytree(sample_root.dataset_root, data)
    seq = sample_root.sequence(PAIR)
    (data / "sequenceFiles" / seq.split / f"{PAIR}.pkl").write_bytes(b"\x80\x02}q\x00(U")
    run = RunSettings(
        name="ic", dataset_root=data, smpl_dir=sample_root.smpl_dir, output_root=tmp_path / "o"
    )
    plan = plan_run(run)
    assert [(s, q) for s, q, _ in plan.bad_sequences] == [(seq.split, PAIR)]
    bad = [j for j in plan.jobs if j.plan_error]
    assert len(bad) == 1 and bad[0].spec.sequence == PAIR
    assert len(plan.jobs) > 1  # the other sequences are planned


@pytest.mark.redis
def test_farm_submit_with_an_empty_smpl_folder_exits_2_before_planning(
    sample_root, tmp_path: Path, r: redis.Redis, server: Any
) -> None:
    empty = tmp_path / "smpl"
    empty.mkdir()
    res = _invoke(
        "submit", str(sample_root.dataset_root), "--smpl", str(empty),
        "--out", str(tmp_path / "out"), "--redis", server.url, "--run", "empty",
    )  # fmt: skip
    assert res.exit_code == ExitCode.USAGE, res.output
    text = _text(res)
    assert str(empty) in text and "SMPL_" in text and ".pkl" in text
    assert r.keys("*") == []  # nothing planned, not even the run


def test_farm_run_with_bad_input_leaves_no_ledger_behind(sample_root, tmp_path: Path) -> None:
    empty, out = tmp_path / "smpl", tmp_path / "out"
    empty.mkdir()
    res = _invoke("run", str(sample_root.dataset_root), "--smpl", str(empty), "--out", str(out))
    assert res.exit_code == ExitCode.USAGE, res.output
    assert "SMPL_" in _text(res)
    assert not (out / ".farm" / "redis").exists()
    res = _invoke(
        "run", str(sample_root.dataset_root), "--smpl", str(sample_root.smpl_dir),
        "--out", str(out), "--sequence", "no_such_sequence_00",
    )  # fmt: skip
    assert res.exit_code == ExitCode.USAGE, res.output
    assert "no_such_sequence_00" in _text(res)
    assert not (out / ".farm" / "redis").exists()


# -- relocation and the settings conflict ------------------------------------------------


def _fail_bad_input(led: Ledger, job_id: str) -> None:
    tok = uuid.uuid4().hex
    assert led.claim(job_id, "w1", tok).ok
    assert led.fail(job_id, tok, FailureClass.BAD_INPUT, "no male SMPL model")


@pytest.mark.redis
def test_a_resubmit_with_the_right_smpl_relocates_the_unfinished_jobs(
    sample_root, tmp_path: Path, r: redis.Redis
) -> None:
    led = Ledger(r, FarmSettings())
    wrong, out = tmp_path / "wrong-smpl", tmp_path / "out"
    wrong.mkdir()
    old = _run(sample_root, wrong, out, sequences=(SOLO, PAIR))
    # As a run planned before its models were checked: every job names the empty folder.
    submit_run(led, old, lambda ids: None, plan=plan_run(old, models=None))
    ids = sorted(led.iter_jobs(old.name))
    _fail_bad_input(led, ids[0])
    record_run_roots(LocalRoot(out), led.job(ids[1]).spec)  # type: ignore[union-attr]

    new = old.model_copy(update={"smpl_dir": sample_root.smpl_dir})
    published: list[str] = []
    result = submit_run(led, new, published.extend, by="dana", output=LocalRoot(out))
    assert result.new_run is False and result.added == []
    assert "relocated" in result.relocated and str(sample_root.smpl_dir) in result.relocated
    assert led.get_run(old.name) == new
    for job_id in ids:
        spec = JobSpec.model_validate_json(r.hget(f"{led.p}:job:{job_id}", "spec"))
        assert spec.smpl_dir == sample_root.smpl_dir, job_id
    assert led.state(ids[0]) == JobState.QUEUED.value and published == [ids[0]]
    h = r.hgetall(f"{led.p}:run:{old.name}")
    assert h["relocated_by"] == "dana" and str(wrong) in json.loads(h["relocated_from"])["smpl_dir"]
    roots = read_run_roots(out, old.name)
    assert roots is not None and roots.smpl_dir == str(sample_root.smpl_dir)
    assert (out / run_roots_rel(old.name)).is_file()
    # The same roots again: nothing moves.
    again = submit_run(led, new, published.extend)
    assert again.relocated == "" and published == [ids[0]]


@pytest.mark.redis
def test_farm_submit_with_the_right_smpl_into_the_same_run_works(
    sample_root, tmp_path: Path, r: redis.Redis, server: Any
) -> None:
    led = Ledger(r, FarmSettings())
    wrong, out = tmp_path / "wrong-smpl", tmp_path / "out"
    wrong.mkdir()
    args = [
        "submit", str(sample_root.dataset_root), "--out", str(out), "--redis", server.url,
        "--run", "fix", "--sequence", SOLO, "--profile", "fast",
    ]  # fmt: skip
    # The run as the CLI would have made it, planned with the empty folder.
    from farm.cli.farm_commands import build_run_settings

    old = build_run_settings(
        name="fix", dataset_root=sample_root.dataset_root, smpl_dir=wrong, output_root=out,
        sequences=[SOLO], profile="fast",
    )  # fmt: skip
    submit_run(led, old, lambda ids: None, plan=plan_run(old, models=None))
    res = _invoke(*args, "--smpl", str(sample_root.smpl_dir))
    assert res.exit_code == ExitCode.OK, res.output
    assert "relocated" in _text(res)
    (job_id,) = led.iter_jobs("fix")
    assert led.job(job_id).spec.smpl_dir == sample_root.smpl_dir.resolve()  # type: ignore[union-attr]


@pytest.mark.redis
def test_a_settings_conflict_names_only_the_keys_that_differ(r: redis.Redis) -> None:
    led = Ledger(r, FarmSettings())
    run = RunSettings(
        name="c", dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=Path("/o")
    )
    led.create_run(run)
    other = run.model_copy(
        update={
            "frame_limit": 7,
            "profile": run.profile.model_copy(update={"max_samples": 16}),
            "dataset_root": Path("/elsewhere"),
        }
    )
    with pytest.raises(LedgerError) as exc:
        led.create_run(other)
    msg = str(exc.value)
    lines = msg.splitlines()
    assert len(lines) <= 5 and len(msg) < 600, msg
    assert "frame_limit: null -> 7" in msg
    assert f"profile.max_samples: {run.profile.max_samples} -> 16" in msg
    assert "dataset_root" not in msg and "scene" not in msg  # only what differs
    assert "another --run" in msg


# -- farm requeue --sequence -------------------------------------------------------------


@pytest.mark.redis
def test_requeue_sequence_takes_split_slash_sequence_and_refuses_a_typo(
    r: redis.Redis, server: Any, tmp_path: Path
) -> None:
    led = Ledger(r, FarmSettings())
    run = RunSettings(name="rq", dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=tmp_path)
    led.create_run(run)
    jobs = [
        make_job(run, "train", "downtown_walking_00", 0, 0, 40, 40),
        make_job(run, "test", "courtyard_pair_00", 0, 0, 40, 40),
        make_job(run, "test", "courtyard_pair_00", 1, 0, 40, 40),
    ]
    led.add_jobs(jobs, enqueue=True)
    for j in jobs:
        _fail_bad_input(led, j.job_id)

    def requeue(*args: str) -> Any:
        return _invoke("requeue", "--redis", server.url, "--run", "rq", *args)

    res = requeue("--sequence", "test/courtyard_pair_00", "--dry-run")
    assert res.exit_code == 0, res.output
    assert _text(res).count("would queue") == 2
    res = requeue("--sequence", "downtown_walking_00")
    assert res.exit_code == 0, res.output
    assert led.state(jobs[0].job_id) == JobState.QUEUED.value
    res = requeue("--sequence", "test/courtyard_pair_01")
    assert res.exit_code == ExitCode.USAGE, res.output
    text = _text(res)
    assert "did you mean 'test/courtyard_pair_00'" in text
    assert "train/downtown_walking_00" in text and "test/courtyard_pair_00" in text
    assert led.state(jobs[1].job_id) == JobState.FAILED.value
    assert requeue("--sequence", "downtown_walkng_00").exit_code == ExitCode.USAGE


# -- farm job's run options and input checks --------------------------------------------


class _Stop(Exception):
    """Raised in place of Blender: the spec the job would have run is kept."""


def test_farm_job_takes_settle_settle_max_and_samples(
    sample_root, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import farm.cli.job_commands as job_commands

    seen: list[JobSpec] = []

    def fake_execute(spec: JobSpec, *_a: Any, **_k: Any) -> Any:
        seen.append(spec)
        raise _Stop

    monkeypatch.setattr(job_commands, "execute_job", fake_execute)
    base = [
        "job", str(sample_root.dataset_root), "--smpl", str(sample_root.smpl_dir),
        "--sequence", SOLO, "--out", str(tmp_path / "out"),
    ]  # fmt: skip
    res = _invoke(*base, "--settle", "3", "--settle-max", "5", "--samples", "7")
    assert isinstance(res.exception, _Stop), res.output
    (spec,) = seen
    assert spec.scene.cloth.settle_frames == 3 and spec.scene.cloth.settle_max_frames == 5
    assert spec.profile.max_samples == 7
    helped = _invoke("job", "--help")
    for flag in ("--settle", "--settle-max", "--samples"):
        assert flag in helped.output
    # Input it cannot use is refused before Blender starts.
    empty = tmp_path / "smpl"
    empty.mkdir()
    res = _invoke(*[str(empty) if a == str(sample_root.smpl_dir) else a for a in base])
    assert res.exit_code == ExitCode.USAGE and len(seen) == 1, res.output
    assert str(empty) in _text(res) and "SMPL_" in _text(res)
    res = _invoke(*base, "--start", "100000")
    assert res.exit_code == ExitCode.USAGE and len(seen) == 1, res.output
    assert "start frame" in _text(res)
