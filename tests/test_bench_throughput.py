"""The arithmetic of bench/bench_throughput.py (bench/throughput_figures.py): the CPU of
a process tree, the split by stage, the projection. Pure Python, no Blender."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import throughput_figures as tf  # noqa: E402


def _timings(**cpu: float) -> dict[str, float]:
    return {f"{k}_cpu_s" if k != "render" else "render_cpu_s": v for k, v in cpu.items()}


def test_stage_cpu_reads_the_cpu_timings_and_blender_start_is_the_rest() -> None:
    t = _timings(prepare=1.0, scene=0.5, settle=10.0, simulate=4.0, render=20.0)
    t.update(composite_cpu_s=0.4, labels_cpu_s=0.6, process_cpu_s=37.5, render_s=99.0)
    got = tf.stage_cpu(t)
    assert got == {
        "prepare": 1.0,
        "scene": 0.5,
        "settle": 10.0,
        "simulate": 4.0,
        "render": 20.0,
        "composite": 0.4,
        "labels": 0.6,
        "blender_start": 2.0,  # 37.5 - (1 + 0.5 + 10 + 4 + 20)
    }


def test_stage_cpu_of_an_old_manifest_without_cpu_fields_is_zero_not_an_error() -> None:
    got = tf.stage_cpu({"render_s": 3.0, "render_cpu_s": 5.0})
    assert got["render"] == 5.0 and got["settle"] == 0.0 and got["blender_start"] == 0.0


def test_split_run_sums_videos_and_the_farm_overhead_is_the_rest() -> None:
    v = _timings(prepare=1, scene=0, settle=8, simulate=2, render=10)
    v.update(composite_cpu_s=0, labels_cpu_s=0, process_cpu_s=22)  # 1 s of start
    split = tf.split_run(60.0, [(4, v), (6, v)])
    assert (split.videos, split.frames) == (2, 10)
    assert split.stages["settle"] == 16 and split.stages["render"] == 20
    assert split.stages["blender_start"] == 2
    assert split.stages["farm_overhead"] == pytest.approx(60 - 44)
    assert split.per_frame == 6.0
    assert sum(split.share(s) for s in tf.STAGES) == pytest.approx(1.0)


def test_per_frame_at_spreads_only_the_per_video_costs() -> None:
    v = _timings(prepare=0, scene=0, settle=50, simulate=10, render=40)
    v.update(composite_cpu_s=0, labels_cpu_s=0, process_cpu_s=100)
    split = tf.split_run(110.0, [(10, v)])  # 10 s of farm overhead
    # per frame: (110 - 50 - 10) / 10 = 5; fixed 60 over 100 frames: 0.6
    assert split.per_frame_at(100) == pytest.approx(5.6)
    assert split.per_frame_at(10) == pytest.approx(split.per_frame)


def test_projected_hours() -> None:
    assert tf.projected_hours(19.0) == pytest.approx(19.0 * 134_422 / 64 / 3600)
    assert math.isnan(tf.split_run(1.0, []).per_frame)


def test_first_videos_takes_the_fewest_subjects_first() -> None:
    subjects = {"pair": 2, "solo_b": 1, "solo_a": 1}
    assert tf.first_videos(subjects, 1) == ["solo_a"]
    assert tf.first_videos(subjects, 2) == ["solo_a", "solo_b"]
    assert tf.first_videos(subjects, 3) == ["solo_a", "solo_b", "pair"]


def test_run_tree_cpu_counts_a_grandchild_that_outlives_its_parent(tmp_path: Path) -> None:
    """The parent exits at once; its child (an orphan, re-parented to us) burns CPU."""
    burn = "import time\nt = time.process_time()\nwhile time.process_time() - t < 0.4: pass\n"
    script = (
        "import subprocess, sys\n"
        f"subprocess.Popen([sys.executable, '-c', {burn!r}])\n"  # not waited for
    )
    run = tf.run_tree_cpu([sys.executable, "-c", script], tmp_path / "log")
    assert run.rc == 0
    assert run.orphans >= 1
    assert run.cpu_s >= 0.4


def test_the_run_split_sums_each_videos_render_phases() -> None:
    a = _timings(render=10.0) | {"render_sync_cpu_s": 1.0, "render_path_trace_cpu_s": 7.0}
    b = _timings(render=6.0) | {"render_sync_cpu_s": 2.0, "render_denoise_cpu_s": 3.0}
    split = tf.split_run(20.0, [(4, a), (2, b)])
    assert split.render_phases == {
        "sync": 3.0, "bvh": 0.0, "path_trace": 7.0, "denoise": 3.0, "write": 0.0,
    }  # fmt: skip
    assert split.phase_per_frame("sync") == pytest.approx(0.5)  # 3 s over 6 frames
    assert split.phase_share("path_trace") == pytest.approx(7.0 / 16.0)
