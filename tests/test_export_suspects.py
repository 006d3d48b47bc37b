"""The export and the ground-truth check's suspects: counted in
``stats.json`` and the printed table, kept by default, left out only on
``farm export --exclude-suspects``, and back on the next export without it.

No Blender: each video is staged as a worker stages one (the sample's own frames
as the composited images, empty blanket masks, ``write_manifest``, ``promote``), with
the verdict of :func:`farm.labels.gt_check.check_video` in ``result.ground_truth``:
one suspect video, one checked and intact, one made before the check (none). The
export is the real one: annotations computed from the sample's sequence files and
SMPL models, through :func:`farm.export.export` and the ``farm export`` command.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from farm_testing import tiny_run
from typer.testing import CliRunner

from farm.cli import app
from farm.contract import JobResult, StopReason
from farm.dataset.threedpw import load_sequence, sequence_path
from farm.export import (
    ComputedSource,
    ExportOptions,
    GroundTruthInputs,
    JsonExclusions,
    Verdict,
    export,
    write_exclusions,
)
from farm.labels.gt_check import FRAME_THRESHOLD, check_video
from farm.scheduler.plan import make_job
from farm.storage.finished_videos import VideoEntry, entry_from_manifest
from farm.storage.layout import MANIFEST, ManifestFrame, promote, staging_dir, write_manifest
from farm.storage.paths import spec_relative_to_roots
from farm.storage.roots import LocalRoot
from farm.storage.run_roots import record_run_roots

PAIR = "courtyard_pair_00"
SOLO = "outdoors_solo_00"
FRAMES = 6


@dataclass(frozen=True)
class SuspectFarm:
    root: Path
    suspect: str  # "<split>/<video>" of the flagged video
    intact: str  # checked, not flagged
    unchecked: str  # made before the check: no ground_truth in its manifest
    reason: str  # the suspect's check reason
    frames: dict[str, int]  # key -> frames


def _stage(sample, root: Path, split: str, seq: str, subject: int, errors: list[float] | None):
    """One finished video, promoted into ``root`` as a worker promotes one: the
    sample's source images as its frames, empty masks, its ground-truth verdict
    from ``errors`` (None: no check). Returns (key, result)."""
    run = tiny_run("gt", sample.dataset_root, sample.smpl_dir, root, frame_limit=FRAMES)
    n = load_sequence(sequence_path(sample.dataset_root, split, seq)).n_frames
    job = make_job(run, split, seq, subject, 0, FRAMES, n)
    spec = job.spec
    staging = staging_dir(root, spec.video_name, "t")
    (staging / "masks").mkdir(parents=True)
    frames = list(range(FRAMES))
    listed = []
    for k in frames:
        src = sample.dataset_root / "imageFiles" / seq / f"image_{k:05d}.jpg"
        shutil.copyfile(src, staging / f"image_{k:05d}.jpg")
        mask = np.zeros((sample.height, sample.width), np.uint8)
        assert cv2.imwrite(str(staging / "masks" / f"image_{k:05d}.png"), mask)
        listed.append(
            ManifestFrame(
                frame=k, image=f"image_{k:05d}.jpg", mask=f"masks/image_{k:05d}.png", coverage=0.0
            )
        )
    result = JobResult(
        spec_digest=spec.digest(),
        video=spec.video_name,
        frames_written=frames,
        stop_reason=StopReason.FRAME_LIMIT,
        blanket_color=(0.2, 0.3, 0.4),
        ground_truth=None if errors is None else check_video(frames, np.array(errors)),
    )
    # As the worker writes it: the spec relative to the run's roots, recorded once.
    write_manifest(staging, spec_relative_to_roots(spec), result, listed)
    record_run_roots(LocalRoot(root), spec)
    assert promote(staging, job.output)
    return f"{split}/{spec.video_name}", result


@pytest.fixture(scope="module")
def farm(sample_root, tmp_path_factory) -> SuspectFarm:
    root = tmp_path_factory.mktemp("gtfarm")
    over, fine = 3 * FRAME_THRESHOLD, FRAME_THRESHOLD / 4
    # 4 of 6 frames off, one without detections (NaN: no evidence either way).
    suspect, bad = _stage(
        sample_root, root, "test", PAIR, 0, [fine, over, over, float("nan"), over, over]
    )
    intact, good = _stage(sample_root, root, "test", PAIR, 1, [fine] * FRAMES)
    unchecked, _ = _stage(sample_root, root, "train", SOLO, 0, None)
    assert bad.ground_truth is not None and bad.ground_truth.suspect, bad.ground_truth
    assert bad.ground_truth.reason
    assert good.ground_truth is not None and not good.ground_truth.suspect, good.ground_truth
    frames = dict.fromkeys((suspect, intact, unchecked), FRAMES)
    return SuspectFarm(root, suspect, intact, unchecked, bad.ground_truth.reason, frames)


def _export(farm: SuspectFarm, out: Path, **kw):  # noqa: ANN202 - ExportReport
    return export(farm.root, out, ComputedSource(GroundTruthInputs()), **kw)


def _cli(farm: SuspectFarm, out: Path, *args: str):  # noqa: ANN202 - click Result
    result = CliRunner().invoke(
        app, ["export", "--farm-out", str(farm.root), "--out", str(out), "--no-ledger", *args]
    )
    assert result.exit_code == 0, result.output
    return result


def _said(result) -> str:  # noqa: ANN001 - click Result
    """The command's output with rich's line wrapping undone."""
    return " ".join(result.output.split())


def _videos_in_json(out: Path, split: str = "test") -> set[str]:
    doc = json.loads((out / "json" / f"3DPW_{split}_new.json").read_text())
    assert {a["blanket_video"] for a in doc["annotations"]} <= {i["video"] for i in doc["images"]}
    return {i["video"] for i in doc["images"]}


def _name(key: str) -> str:
    return key.split("/", 1)[1]


def _stats(out: Path) -> dict:
    return json.loads((out / "stats.json").read_text())


# --- the manifest's verdict ------------------------------------------------------------


def test_the_manifests_verdict_reaches_the_video_entry(farm: SuspectFarm) -> None:
    got = {}
    for key in (farm.suspect, farm.intact, farm.unchecked):
        split, video = key.split("/")
        seq = PAIR if split == "test" else SOLO
        path = farm.root / split / seq / video / MANIFEST
        got[key] = entry_from_manifest(path, "sha")
    s, i, u = got[farm.suspect], got[farm.intact], got[farm.unchecked]
    assert (s.gt_checked, s.gt_suspect, s.gt_reason) == (True, True, farm.reason)
    assert (i.gt_checked, i.gt_suspect, i.gt_reason) == (True, False, "")
    assert (u.gt_checked, u.gt_suspect, u.gt_reason) == (False, False, "")
    assert VideoEntry.from_json(s.to_json()) == s
    assert VideoEntry.from_cache(s.to_json()) == s
    # An entry cached before the fields existed is not trusted: its manifest is read again.
    old = {k: v for k, v in s.to_json().items() if not k.startswith("gt_")}
    assert VideoEntry.from_cache(old) is None
    assert VideoEntry.from_cache({**s.to_json(), "field_of_a_newer_farm": 1}) is None


# --- statistics and the default export -----------------------------------------------------


def test_stats_count_suspects_and_the_default_export_keeps_them(
    farm: SuspectFarm, tmp_path
) -> None:
    out = tmp_path / "export"
    report = _export(farm, out)
    assert sorted(report.written) == sorted(farm.frames)
    assert not [s for s in report.skipped if s.category == "gt_suspect"]
    assert _name(farm.suspect) in _videos_in_json(out)
    assert (out / "test" / PAIR / _name(farm.suspect)).is_dir()

    stats = _stats(out)
    test, train, total = stats["splits"]["test"], stats["splits"]["train"], stats["total"]
    assert stats["exclude_suspects"] is False
    assert test["gt_checked"] == {"videos": 2, "frames": 2 * FRAMES}
    assert test["gt_suspect"] == {"videos": 1, "frames": FRAMES}
    assert test["gt_suspect_exported"] == {"videos": 1, "frames": FRAMES}
    assert test["exported"] == {"videos": 2, "frames": 2 * FRAMES}
    zero = {"videos": 0, "frames": 0}
    assert train["gt_checked"] == train["gt_suspect"] == train["gt_suspect_exported"] == zero
    assert total["gt_checked"] == test["gt_checked"]
    assert total["gt_suspect"] == total["gt_suspect_exported"] == {"videos": 1, "frames": FRAMES}
    assert total["exported"]["videos"] == 3


def test_an_operators_exclusion_of_a_suspect_wins(farm: SuspectFarm, tmp_path) -> None:
    excl = tmp_path / "x.json"
    write_exclusions(excl, {farm.suspect: Verdict("excluded", "gt_error", "reviewed")})
    report = _export(
        farm,
        tmp_path / "e",
        exclusions=JsonExclusions(excl),
        options=ExportOptions(exclude_suspects=True),
    )
    (skip,) = [s for s in report.skipped if s.key == farm.suspect]
    assert (skip.category, skip.reason) == ("excluded", "gt_error")
    st = report.stats.splits["test"]
    assert st.excluded_by_reason["gt_error"].videos == 1 and "gt_suspect" not in st.skipped
    assert st.gt_suspect.videos == 1 and st.gt_suspect_exported.videos == 0


# --- farm export --exclude-suspects, and back -------------------------------------------------


def test_exclude_suspects_leaves_them_out_and_a_run_without_brings_them_back(
    farm: SuspectFarm, tmp_path
) -> None:
    out = tmp_path / "cli"
    suspect = _name(farm.suspect)
    first = _cli(farm, out)
    assert "gt_suspect exported" in first.output  # the table's rows
    assert "skipped: gt_suspect" not in first.output
    assert "1 exported videos are flagged gt_suspect" in _said(first)
    assert "3 videos written" in _said(first)
    assert suspect in _videos_in_json(out)

    left = _cli(farm, out, "--exclude-suspects")
    # The table counts it, the list of skipped videos says why (in full: stats.json).
    assert "skipped: gt_suspect" in left.output and "gt_suspect: SMPL joints" in left.output
    assert "0 videos written, 2 unchanged, 1 removed" in _said(left)
    assert "are flagged gt_suspect" not in _said(left)
    assert not (out / "test" / PAIR / suspect).exists()
    assert _videos_in_json(out) == {_name(farm.intact)}
    stats = _stats(out)
    assert stats["exclude_suspects"] is True
    test = stats["splits"]["test"]
    assert test["skipped"] == {"gt_suspect": {"videos": 1, "frames": FRAMES}}
    assert test["gt_suspect"] == {"videos": 1, "frames": FRAMES}  # still flagged...
    assert test["gt_suspect_exported"] == {"videos": 0, "frames": 0}  # ...no longer exported
    assert test["exported"] == {"videos": 1, "frames": FRAMES}
    assert test["generated"]["videos"] == 2 and test["excluded"]["videos"] == 0
    (skip,) = [s for s in stats["skipped"] if s["key"] == farm.suspect]
    assert skip["category"] == "gt_suspect"
    assert skip["reason"] == f"gt_suspect: {farm.reason}"
    index = json.loads((out / "export_index.json").read_text())
    assert farm.suspect not in index["videos"] and farm.intact in index["videos"]

    back = _cli(farm, out, "--json")  # the flag is not sticky: the suspect returns
    stats = json.loads(back.output)
    assert stats["exclude_suspects"] is False and stats["skipped"] == []
    assert stats["splits"]["test"]["gt_suspect_exported"] == {"videos": 1, "frames": FRAMES}
    assert (out / "test" / PAIR / suspect).is_dir()
    assert _videos_in_json(out) == {suspect, _name(farm.intact)}
    index = json.loads((out / "export_index.json").read_text())
    assert farm.suspect in index["videos"]

    again = _cli(farm, out)
    assert "0 videos written, 3 unchanged, 0 removed" in _said(again)


def test_an_index_cached_before_the_check_is_read_again(farm: SuspectFarm, tmp_path) -> None:
    """An export index written by a farm without the check's fields: its cached
    entries would say "not suspect" for unchanged manifests; they are dropped and
    the manifests read again, and no video is rebuilt for it."""
    out = tmp_path / "old"
    _export(farm, out)
    path = out / "export_index.json"
    index = json.loads(path.read_text())
    index["manifests"] = [
        {k: v for k, v in e.items() if not k.startswith("gt_")} for e in index["manifests"]
    ]
    path.write_text(json.dumps(index))
    report = _export(farm, out, options=ExportOptions(exclude_suspects=True))
    assert report.written == [] and report.removed == [farm.suspect]
    assert report.stats.splits["test"].gt_suspect.videos == 1
    assert [s.key for s in report.skipped if s.category == "gt_suspect"] == [farm.suspect]
    saved = json.loads(path.read_text())["manifests"]
    assert all("gt_suspect" in e for e in saved)
