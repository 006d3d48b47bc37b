"""Planning and the 48-frame follow-up rule (pure functions, no Redis, no Blender)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from farm.contract import MIN_RESTART_GAP, DeviceSettings, JobStage, derive_seed
from farm.errors import DataError
from farm.scheduler.plan import (
    RunSettings,
    TrackValidity,
    follow_up_job,
    job_frame_limit,
    job_id,
    make_job,
    next_start,
    plan_run,
    plan_track,
    render_jobs,
    segments,
    valid_stretches,
)


def _run(**kw: object) -> RunSettings:
    return RunSettings(
        name=kw.pop("name", "r1"),  # type: ignore[arg-type]
        dataset_root=Path("/data/3dpw"),
        smpl_dir=Path("/data/smpl"),
        output_root=Path("/out"),
        **kw,  # type: ignore[arg-type]
    )


# -- the design's worked example ---------------------------------------------------------


def test_worked_example_of_the_design_notes() -> None:
    """600 frames, all valid: falls off at 31, check fails at 300, then runs to the end."""
    valid = np.ones(600, bool)
    run = _run()
    (first,) = plan_track(run, "train", "seqA", 0, valid)
    assert first.spec.start_frame == 0 and first.segment_end == 600
    assert first.spec.frame_limit is None  # the segment is the whole sequence

    assert next_start(0, 31, 600) == 48  # max(31, 0 + 48)
    second = follow_up_job(
        run, first.spec, stop_frame=31, segment_end=600, sequence_frames=600, previous=first.job_id
    )
    assert second is not None and second.spec.start_frame == 48
    assert second.previous == first.job_id
    assert second.job_id == "r1/train/seqA_s0_f00048"

    assert next_start(48, 300, 600) == 300  # max(300, 48 + 48)
    third = follow_up_job(
        run,
        second.spec,
        stop_frame=300,
        segment_end=600,
        sequence_frames=600,
        previous=second.job_id,
    )
    assert third is not None and third.spec.start_frame == 300

    # Runs to the end: stop_frame None, no follow-up.
    assert next_start(300, None, 600) is None
    assert (
        follow_up_job(
            run, third.spec, stop_frame=None, segment_end=600, sequence_frames=600, previous=""
        )
        is None
    )


def test_the_gap_rule_wins_over_an_early_stop() -> None:
    assert next_start(0, 1, 600) == MIN_RESTART_GAP
    assert next_start(100, 101, 600) == 148
    assert next_start(100, 148, 600) == 148
    assert next_start(100, 149, 600) == 149


def test_no_follow_up_at_or_past_the_segment_end() -> None:
    assert next_start(0, 31, 40) is None  # 48 >= 40
    assert next_start(0, 31, 48) is None
    assert next_start(0, 31, 49) == 48
    assert next_start(0, 200, 200) is None


def test_the_next_valid_frame_is_taken_after_an_invalid_stretch() -> None:
    valid = np.ones(600, bool)
    valid[100:150] = False
    # The job stopped at the invalid pose at 100: next valid frame at/after max(100, 48).
    assert next_start(0, 100, 600, valid) == 150
    # A stop inside the valid part just obeys the gap rule.
    assert next_start(150, 160, 600, valid) == 198
    # Nothing valid left before the end.
    valid[500:] = False
    assert next_start(460, 470, 600, valid) is None


def test_a_stop_before_the_start_is_a_bug() -> None:
    with pytest.raises(ValueError, match="before the video's start"):
        next_start(100, 99, 600)


def test_follow_up_chains_keep_the_rule_for_any_stops() -> None:
    rng = np.random.default_rng(7)
    for _ in range(200):
        n = int(rng.integers(50, 2000))
        start, seg_end, chain = 0, n, [0]
        while True:
            stop = int(rng.integers(start + 1, n + 1))
            nxt = next_start(start, None if stop >= n else stop, seg_end)
            if nxt is None:
                break
            assert nxt >= start + MIN_RESTART_GAP
            assert nxt >= stop
            assert nxt < seg_end
            chain.append(nxt)
            start = nxt
        assert chain == sorted(set(chain))


# -- stretches, windows, frame limits ----------------------------------------------------


def test_valid_stretches() -> None:
    v = np.array([0, 1, 1, 0, 0, 1, 0, 1, 1, 1], bool)
    assert valid_stretches(v) == [(1, 3), (5, 6), (7, 10)]
    assert valid_stretches(np.zeros(5, bool)) == []
    assert valid_stretches(np.ones(4, bool)) == [(0, 4)]
    assert valid_stretches([]) == []


def test_segments_with_windows_and_a_minimum_length() -> None:
    v = np.ones(600, bool)
    v[250:260] = False
    assert segments(v) == [(0, 250), (260, 600)]
    assert segments(v, window=100) == [
        (0, 100),
        (100, 200),
        (200, 250),
        (260, 360),
        (360, 460),
        (460, 560),
        (560, 600),
    ]
    v2 = np.array([1, 1, 0, 1, 1, 1, 1, 1, 0], bool)
    assert segments(v2, min_frames=3) == [(3, 8)]
    # A window tail shorter than the minimum joins the previous window.
    assert segments(np.ones(205, bool), window=100, min_frames=10) == [(0, 100), (100, 205)]


def test_frame_limit_of_a_job() -> None:
    assert job_frame_limit(_run(), 0, 600, 600) is None
    assert job_frame_limit(_run(), 48, 200, 600) == 152  # stops at the window's end
    assert job_frame_limit(_run(frame_limit=3), 48, 200, 600) == 3
    assert job_frame_limit(_run(frame_limit=500), 48, 200, 600) == 152


def test_planned_jobs_per_stretch_with_ids_seeds_and_outputs() -> None:
    run = _run(name="lab1", window=200, frame_limit=None)
    v = np.ones(600, bool)
    v[300:320] = False
    jobs = plan_track(run, "validation", "downtown_walk_00", 1, v)
    starts = [j.spec.start_frame for j in jobs]
    assert starts == [0, 200, 320, 520]
    assert [j.segment_end for j in jobs] == [200, 300, 520, 600]
    assert [j.frames_expected for j in jobs] == [200, 100, 200, 80]
    assert [j.spec.frame_limit for j in jobs] == [200, 100, 200, None]
    for j in jobs:
        s = j.spec
        assert j.job_id == f"lab1/validation/downtown_walk_00_s1_f{s.start_frame:05d}"
        assert s.seed == derive_seed("lab1", "validation", "downtown_walk_00", 1, s.start_frame)
        assert j.output == Path("/out/validation/downtown_walk_00") / s.video_name
        assert s.run == "lab1" and s.subject == 1
    # The same inputs plan the same jobs (ids, seeds, specs).
    again = plan_track(run, "validation", "downtown_walk_00", 1, v)
    assert [j.spec.digest() for j in again] == [j.spec.digest() for j in jobs]


def test_plan_run_keeps_going_past_a_malformed_sequence() -> None:
    files = [
        ("train", "good_a", Path("/d/good_a.pkl")),
        ("train", "broken", Path("/d/broken.pkl")),
        ("test", "good_b", Path("/d/good_b.pkl")),
    ]

    def finder(root: Path, splits: object) -> list[tuple[str, str, Path]]:
        return [f for f in files if splits is None or f[0] in splits]  # type: ignore[operator]

    def reader(path: Path) -> TrackValidity:
        if path.stem == "broken":
            raise DataError(path, "poses", "an (N, 72) array", "shape (3,)")
        v = np.ones(100, bool)
        return TrackValidity(n_frames=100, valid=(v, v.copy()))

    plan = plan_run(_run(), finder=finder, reader=reader)
    assert plan.sequences == 3 and plan.tracks == 4
    ids = [j.job_id for j in plan.jobs]
    assert ids == [
        "r1/train/good_a_s0_f00000",
        "r1/train/good_a_s1_f00000",
        "r1/train/broken_s0_f00000",
        "r1/test/good_b_s0_f00000",
        "r1/test/good_b_s1_f00000",
    ]
    broken = plan.jobs[2]
    assert (
        broken.plan_error and "broken.pkl" in broken.plan_error and "'poses'" in broken.plan_error
    )
    assert plan.bad_sequences == [("train", "broken", broken.plan_error)]

    only_test = plan_run(_run(splits=("test",)), finder=finder, reader=reader)
    assert [j.spec.split for j in only_test.jobs] == ["test", "test"]
    chosen = plan_run(_run(sequences=("good_b",)), finder=finder, reader=reader)
    assert [j.spec.sequence for j in chosen.jobs] == ["good_b", "good_b"]
    with pytest.raises(ValueError, match="nope"):
        plan_run(_run(sequences=("good_b", "nope")), finder=finder, reader=reader)
    with pytest.raises(ValueError, match="unknown split"):
        plan_run(_run(splits=("training",)), finder=finder, reader=reader)


def test_job_ids_are_deterministic_and_distinct() -> None:
    assert job_id("r", "train", "s", 0, 48) == "r/train/s_s0_f00048"
    a = make_job(_run(), "train", "s", 0, 48, 600, 600)
    b = make_job(_run(), "train", "s", 0, 48, 600, 600)
    c = make_job(_run(name="r2"), "train", "s", 0, 48, 600, 600)
    assert a.job_id == b.job_id and a.spec == b.spec
    assert c.job_id != a.job_id and c.spec.seed != a.spec.seed


# -- split stages: the track's name ------------------------------------------------------


def test_a_split_run_on_an_object_store_is_accepted_and_names_its_track_by_key() -> None:
    """Split stages on ``s3://`` (refused before tracks went through the object store):
    a stage job names its track relative to the output root, the same for both kinds
    of root, so the ledger never holds a URL mangled by ``Path`` (``s3:/bucket``)."""
    run = RunSettings(
        name="r1",
        dataset_root=Path("/data/3dpw"),
        smpl_dir=Path("/data/smpl"),
        output_root="s3://bucket/x",
        variants=2,
    )
    assert run.split and run.output_root == "s3://bucket/x"
    assert RunSettings.model_validate_json(run.model_dump_json()) == run
    rel = Path(".farm/tracks/r1/train/seqA_s0_f00000.npz")
    sim = make_job(run, "train", "seqA", 0, 0, 600, 600)
    assert sim.spec.stage is JobStage.SIMULATE and sim.spec.cloth_track == rel
    assert sim.job_id == "r1/train/seqA_s0_f00000.sim"
    assert sim.output == f"s3://bucket/x/{rel}"
    assert "s3:" not in sim.spec.model_dump_json()
    renders = render_jobs(
        run, sim.spec, frames=5, segment_end=600, sequence_frames=600, previous=sim.job_id
    )
    assert [r.spec.cloth_track for r in renders] == [rel, rel]
    assert [r.output for r in renders] == [
        "s3://bucket/x/train/seqA/seqA_s0_f00000",
        "s3://bucket/x/train/seqA/seqA_s0_f00000_v1",
    ]
    # A path root: the same key in the spec, the file's path as the simulation's output.
    local = make_job(_run(split_stages=True), "train", "seqA", 0, 0, 600, 600)
    assert local.spec.cloth_track == rel and local.output == Path("/out") / rel
    one = RunSettings(
        name="r1",
        dataset_root=Path("/d"),
        smpl_dir=Path("/m"),
        output_root="s3://b-1/x",
        split_stages=True,
    )
    assert one.split and one.variants == 1


def test_a_videos_digest_ignores_its_roots_and_where_its_track_was_read() -> None:
    from farm.storage.paths import spec_relative_to_roots
    from farm.worker.procedure import canonical_digest

    combined = make_job(_run(), "train", "seqA", 0, 0, 600, 600).spec
    assert combined.stage is JobStage.ALL and combined.cloth_track is None
    bare = spec_relative_to_roots(combined).model_copy(update={"device": DeviceSettings()})
    assert canonical_digest(combined) == bare.digest()  # the spec its manifest records
    elsewhere = combined.model_copy(
        update={"dataset_root": Path("/mnt/3dpw"), "smpl_dir": Path("/mnt/smpl")}
    )
    assert canonical_digest(elsewhere) == canonical_digest(combined)
    assert canonical_digest(combined.model_copy(update={"seed": 7})) != canonical_digest(combined)
    run = _run(variants=2)
    sim = make_job(run, "train", "seqA", 0, 0, 600, 600)
    (v0, v1) = render_jobs(
        run, sim.spec, frames=5, segment_end=600, sequence_frames=600, previous=sim.job_id
    )
    # The manifest records the copy its Blender read (an object store's download).
    read = v0.spec.model_copy(
        update={"cloth_track": Path("/scratch/w/attempt1.x/seqA_s0_f00000.npz")}
    )
    assert canonical_digest(read) == canonical_digest(v0.spec) != canonical_digest(v1.spec)
