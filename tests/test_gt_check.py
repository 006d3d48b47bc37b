"""The ground-truth check on the sample: a displaced stretch is flagged, intact data is not.

The sample is written with ``write_sample(displace=...)``: one subject's stored ground
truth shifted over a stretch, another's turned round, while the images and ``poses2d``
keep the true people. Each subject's per-frame error comes through the real readers
(``load_sequence``, ``GroundTruthInputs`` / ``subject_frames``, ``cam_to_pixels``,
``bbox_xywh``: what the labels are computed from) and ``frame_errors``; the videos are
those the farm would render: a video from the start of each valid stretch, stopping
after 24 frames, its follow-up from the scheduler's 48-frame rule (``next_start``),
and one video running over the whole stretch.

The intact false-positive rate (frames over the threshold / evidence frames) is
measured on every subject of the ``full`` scene set and printed (``pytest -s``).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from farm_testing import displaced_frames
from typer.testing import CliRunner

from farm.cli import app
from farm.dataset.threedpw import find_sequences, load_sequence
from farm.labels import camera
from farm.labels.ground_truth import GroundTruthInputs, subject_frames
from farm.labels.gt_check import (
    FRAME_THRESHOLD,
    MIN_EVIDENCE_FRAMES,
    MIN_OVER_FRAMES,
    SUSPECT_SHARE,
    check_video,
    frame_errors,
)
from farm.sample import GtDisplacement, SampleInfo, write_sample
from farm.sample.sequence import DISPLACEMENTS_FILE
from farm.scheduler.plan import next_start, segments
from farm.storage.finished_videos import VideoFolder

FRAMES = 96  # two 48-frame restarts per stretch
WIDTH, HEIGHT = 180, 320
#: An early-stopping video's length: its follow-up starts 48 frames after it did.
SHORT_VIDEO = 24
PAIR, SOLO = "courtyard_pair_00", "outdoors_solo_00"
#: A translation error of 30 cm across the side-view camera's line of sight, and an
#: orientation flipped by 180 degrees (the typical 3DPW failures).
SHIFTED = GtDisplacement(sequence=PAIR, subject=1, first=50, last=69, shift_m=(0.3, 0.0, 0.0))
TURNED = GtDisplacement(sequence=SOLO, subject=0, first=10, last=29, rotate_deg=180.0)


@dataclass(frozen=True)
class Track:
    """One subject's per-frame error over the whole sequence."""

    sequence: str
    subject: int
    valid: np.ndarray  # (N,) campose_valid: the farm renders only valid frames
    errors: np.ndarray  # (N,) frame_errors, NaN = no evidence


def _tracks(sample: SampleInfo) -> dict[tuple[str, int], Track]:
    """Every subject's frame errors, from the files as the labels read them."""
    inputs = GroundTruthInputs()
    out: dict[tuple[str, int], Track] = {}
    for split, name, path in find_sequences(sample.dataset_root):
        seq = load_sequence(path, split)
        frames = tuple(range(seq.n_frames))
        entry = VideoFolder(
            split=split,
            sequence=name,
            video=f"{name}_whole",
            folder=str(sample.root),
            frames=frames,
            masks=(),
            dataset_root=str(sample.dataset_root),
            smpl_dir=str(sample.smpl_dir),
        )
        focal = np.array([seq.K[0, 0], seq.K[1, 1]])
        princpt = np.array([seq.K[0, 2], seq.K[1, 2]])
        for body in subject_frames(inputs, entry, seq, np.arange(seq.n_frames)):
            joints_uv = camera.cam_to_pixels(body.joints_cam, focal, princpt)[..., :2]
            boxes = np.full((seq.n_frames, 4), np.nan)
            for row in range(seq.n_frames):
                v = camera.cam_to_pixels(body.vertices_cam[row], focal, princpt)
                box = camera.bbox_xywh(v[v[:, 2] > 0, :2], seq.width, seq.height)
                if box is not None:
                    boxes[row] = box
            errors = frame_errors(body.joint_2d, joints_uv, boxes)
            out[(name, body.person)] = Track(name, body.person, body.valid, errors)
    return out


def _farm_videos(valid: np.ndarray) -> list[range]:
    """The videos the farm would render of a subject: per stretch of valid frames, a
    video from its start that stops after SHORT_VIDEO frames, the follow-ups the
    48-frame rule starts, and a video that runs to the stretch's end."""
    videos = []
    for a, b in segments(valid):
        videos.append(range(a, b))
        start: int | None = a
        while start is not None:
            stop = min(start + SHORT_VIDEO, b)
            videos.append(range(start, stop))
            start = next_start(start, stop, b, valid)
    return videos


@pytest.fixture(scope="module")
def displaced(tmp_path_factory: pytest.TempPathFactory) -> SampleInfo:
    return write_sample(
        tmp_path_factory.mktemp("gt-displaced"),
        n_frames=FRAMES,
        width=WIDTH,
        height=HEIGHT,
        displace=[SHIFTED, TURNED],
    )


@pytest.fixture(scope="module")
def displaced_tracks(displaced: SampleInfo) -> dict[tuple[str, int], Track]:
    return _tracks(displaced)


@pytest.fixture(scope="module")
def intact_tracks(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, int], Track]:
    full = write_sample(
        tmp_path_factory.mktemp("gt-intact"),
        n_frames=FRAMES,
        width=WIDTH,
        height=HEIGHT,
        scenes="full",
    )
    assert full.displaced == () and not (full.root / DISPLACEMENTS_FILE).exists()
    return _tracks(full)


def test_the_sample_records_what_it_displaced(displaced: SampleInfo) -> None:
    assert displaced.displaced == (SHIFTED, TURNED)
    assert displaced_frames(displaced.sequence(PAIR), 1) == tuple(range(50, 70))
    assert displaced_frames(displaced.sequence(PAIR), 0) == ()
    assert displaced_frames(displaced.sequence(SOLO), 0) == tuple(range(10, 30))
    record = json.loads((displaced.root / DISPLACEMENTS_FILE).read_text())
    assert [GtDisplacement.model_validate(d) for d in record["displaced"]] == [SHIFTED, TURNED]


@pytest.mark.parametrize("displacement", [SHIFTED, TURNED], ids=["shift", "turn"])
def test_a_displaced_stretch_is_flagged(
    displaced: SampleInfo,
    displaced_tracks: dict[tuple[str, int], Track],
    displacement: GtDisplacement,
) -> None:
    track = displaced_tracks[(displacement.sequence, displacement.subject)]
    moved = set(displaced_frames(displaced.sequence(displacement.sequence), track.subject))
    inside = np.array(sorted(moved))
    outside = np.array([f for f in range(FRAMES) if f not in moved])
    err = track.errors
    assert np.isfinite(err).all()
    print(
        f"\n{displacement.describe()}: displaced frames' error min {err[inside].min():.3f},"
        f" median {np.median(err[inside]):.3f}, max {err[inside].max():.3f}; the subject's"
        f" other frames max {err[outside].max():.3f} (threshold {FRAME_THRESHOLD})"
    )
    # Frame level: every displaced frame over the threshold, every other one under.
    assert (err[inside] > FRAME_THRESHOLD).all()
    assert (err[outside] < FRAME_THRESHOLD).all()

    videos = _farm_videos(track.valid)
    flagged = 0
    for frames in videos:
        check = check_video(list(frames), err[list(frames)])
        n_moved = len(moved.intersection(frames))
        assert check.over_frames == n_moved, (frames, check)
        expected = (
            check.evidence_frames >= MIN_EVIDENCE_FRAMES
            and n_moved >= MIN_OVER_FRAMES
            and n_moved / check.evidence_frames >= SUSPECT_SHARE
        )
        assert check.suspect == expected, (frames, check)
        if n_moved == 0:
            assert not check.suspect and check.reason == ""
        if check.suspect:
            flagged += 1
            assert check.worst_frames[0] in moved
            assert f"frame {check.worst_frames[0]}" in check.reason
            assert check.worst_errors[0] == pytest.approx(err[check.worst_frames[0]])
    # The 24-frame video that holds the stretch's frames is among the flagged ones.
    covering = [v for v in videos if len(v) == SHORT_VIDEO and len(moved.intersection(v)) >= 12]
    assert covering
    for frames in covering:
        assert check_video(list(frames), err[list(frames)]).suspect
    assert flagged >= len(covering)


def test_intact_subjects_are_never_suspect(
    intact_tracks: dict[tuple[str, int], Track],
    displaced_tracks: dict[tuple[str, int], Track],
) -> None:
    # The full scene set: the walking pair (with its invalid stretch), the walker, and
    # two calm subjects; and the displaced sample's intact subject (the pair's other).
    tracks = list(intact_tracks.values()) + [displaced_tracks[(PAIR, 0)]]
    assert {(t.sequence, t.subject) for t in intact_tracks.values()} == {
        (PAIR, 0),
        (PAIR, 1),
        (SOLO, 0),
        ("downtown_standing_00", 0),
        ("courtyard_standing_00", 0),
    }
    n_videos = 0
    for track in tracks:
        for frames in _farm_videos(track.valid):
            check = check_video(list(frames), track.errors[list(frames)])
            assert not check.suspect, (track.sequence, track.subject, frames, check)
            assert check.evidence_frames >= MIN_EVIDENCE_FRAMES  # the verdict had evidence
            n_videos += 1
    # Frame level, over the frames the farm renders (valid camera poses).
    rendered = np.concatenate([t.errors[t.valid] for t in intact_tracks.values()])
    evidence = rendered[np.isfinite(rendered)]
    over = int((evidence > FRAME_THRESHOLD).sum())
    rate = over / len(evidence)
    print(
        f"\nintact sample ({len(intact_tracks)} subjects, {FRAMES} frames each, {n_videos}"
        f" videos incl. the displaced sample's intact subject): {over} of {len(evidence)}"
        f" evidence frames over the threshold {FRAME_THRESHOLD} -> false-positive rate"
        f" {rate:.2%}; frame error median {np.median(evidence):.4f}, 99th percentile"
        f" {np.percentile(evidence, 99):.4f}, max {evidence.max():.4f};"
        f" {len(rendered) - len(evidence)} frames without evidence"
    )
    assert len(evidence) >= 0.9 * len(rendered)  # the detections are there to judge by
    assert rate < 0.01


def test_the_intact_subject_beside_a_displaced_one_is_unchanged(
    displaced_tracks: dict[tuple[str, int], Track],
    intact_tracks: dict[tuple[str, int], Track],
) -> None:
    """Displacing subject 1 leaves subject 0 of the same sequence exactly as it was."""
    np.testing.assert_array_equal(
        displaced_tracks[(PAIR, 0)].errors, intact_tracks[(PAIR, 0)].errors
    )
    intact = intact_tracks[(PAIR, 1)].errors
    moved = displaced_tracks[(PAIR, 1)].errors
    np.testing.assert_array_equal(moved[:50], intact[:50])
    np.testing.assert_array_equal(moved[70:], intact[70:])


# --- the CLI option --------------------------------------------------------------------


def _plain(text: str) -> str:
    """The CLI's error box as one line: rich wraps it and draws borders."""
    return re.sub(r"\s+", " ", re.sub(r"[│╭╮╰╯─]", " ", text))


@pytest.mark.parametrize(
    ("value", "why"),
    [
        ("courtyard_pair_00:1:50-69", "3 ':'-separated fields"),
        ("courtyard_pair_00:1:50-69:0.3,0,0:20:9", "6 ':'-separated fields"),
        ("courtyard_pair_00:one:50-69:0.3,0,0", "subject 'one' is not an integer"),
        ("courtyard_pair_00:1:50:0.3,0,0", "frames '50' are not FIRST-LAST"),
        ("courtyard_pair_00:1:60-50:0.3,0,0", "frame range 60-50 ends before it starts"),
        ("courtyard_pair_00:1:50-69:0.3,0", "shift '0.3,0' is not three numbers"),
        ("courtyard_pair_00:1:50-69:0.3,0,x", "shift '0.3,0,x' is not three numbers"),
        ("courtyard_pair_00:1:50-69:0.3,0,0:much", "rotation 'much' is not a number"),
        ("courtyard_pair_00:1:50-69:0,0,0", "moves nothing"),
        ("courtyard_pair_00:1:50-69:inf,0,0", "finite"),
        ("courtyard_pair_00:-1:50-69:0.3,0,0", "subject: Input should be greater than"),
    ],
)
def test_displace_gt_option_rejects_malformed_values(tmp_path: Path, value: str, why: str) -> None:
    out = tmp_path / "s"
    res = CliRunner().invoke(app, ["sample", str(out), "--frames", "8", "--displace-gt", value])
    text = _plain(res.output)
    assert res.exit_code == 2, res.output
    assert "--displace-gt" in text and why in text, text
    assert "SEQUENCE:SUBJECT:FIRST-LAST:DX,DY,DZ[:DEG]" in text, text
    assert not out.exists()  # refused before anything was written


@pytest.mark.parametrize(
    ("value", "why"),
    [
        ("nowhere_00:0:1-2:0.3,0,0", "no sequence 'nowhere_00' in this sample"),
        ("downtown_standing_00:0:1-2:0.3,0,0", "no sequence 'downtown_standing_00'"),
        ("outdoors_solo_00:1:1-2:0.3,0,0", "outdoors_solo_00 has subjects 0..0"),
        ("courtyard_pair_00:1:5-8:0.3,0,0", "the sequences have frames 0..7"),
    ],
)
def test_displace_gt_option_rejects_what_the_sample_lacks(
    tmp_path: Path, value: str, why: str
) -> None:
    out = tmp_path / "s"
    res = CliRunner().invoke(app, ["sample", str(out), "--frames", "8", "--displace-gt", value])
    text = _plain(res.output)
    assert res.exit_code == 2, res.output
    assert "--displace-gt" in text and why in text, text
    assert not out.exists()  # checked against the scenes before anything was written


def test_displace_gt_option_writes_and_reports(tmp_path: Path) -> None:
    out = tmp_path / "s"
    res = CliRunner().invoke(
        app,
        [
            "sample",
            str(out),
            *("--frames", "8", "--width", "96", "--height", "128"),
            *("--displace-gt", "courtyard_pair_00:1:2-4:0.3,0,0:15"),
            *("--displace-gt", "outdoors_solo_00:0:0-7:0,0,-0.25"),
        ],
    )
    assert res.exit_code == 0, res.output
    text = _plain(res.output)
    assert (
        "ground truth displaced: courtyard_pair_00 subject 1 frames 2-4: shifted (0.3, 0, 0) m,"
        " turned 15 deg about the vertical" in text
    ), text
    assert "outdoors_solo_00 subject 0 frames 0-7: shifted (0, 0, -0.25) m" in text, text
    record = json.loads((out / DISPLACEMENTS_FILE).read_text())["displaced"]
    assert [GtDisplacement.model_validate(d) for d in record] == [
        GtDisplacement(
            sequence=PAIR, subject=1, first=2, last=4, shift_m=(0.3, 0, 0), rotate_deg=15
        ),
        GtDisplacement(sequence=SOLO, subject=0, first=0, last=7, shift_m=(0, 0, -0.25)),
    ]
    seq = load_sequence(out / "3DPW" / "sequenceFiles" / "train" / f"{SOLO}.pkl")
    assert seq.n_frames == 8
