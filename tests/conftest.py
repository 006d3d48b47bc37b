"""Shared fixtures and the suite's shape: the sample (``sample_root``, ``sample60``), Redis
(``redis_server``, ``server``/``r``), the heaviest files first under xdist, and the
markers (``browser`` added from the fixtures); README, "Tests".
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import redis

# Every worker the suite starts (in-process settings, `farm run`, `farm worker`) skips
# the start-up device probe unless its test turns it on (test_device_probe.py and the
# probe fault in test_faults.py do): the probe is a Blender start and a Cycles render
# per worker, and forty-odd places start one.
os.environ.setdefault("FARM_DEVICE_PROBE", "0")

#: Small enough to be cheap (a few seconds), long enough for the 6-frame invalid stretch
#: in the middle of the two-subject sequence; 3DPW's portrait aspect ratio.
SAMPLE_FRAMES = 40
SAMPLE_WIDTH = 180
SAMPLE_HEIGHT = 320

#: Test files by their measured time (the sum of their tests' `--durations`), longest
#: first: xdist hands files out in collection order, and longest-first keeps the tail
#: short. Files not named here follow, in their usual order (they take seconds).
HEAVY_FIRST = (
    "test_farm_run.py",
    "test_deploy_faults.py",
    "test_blanket_fidelity.py",
    "test_faults.py",
    "test_storage_s3.py",
    "test_compose_stack.py",
    "test_blender_job.py",
    "test_dashboard.py",
    "test_dashboard_ledger.py",
    "test_split_stages.py",
    "test_run_control.py",
    "test_connect_errors.py",
    "test_dashboard_live.py",
    "test_blender_session.py",
    "test_other_subjects.py",
    "test_worker_sigterm.py",
    "test_gt_check.py",
    "test_slurm_cluster.py",
    "test_stages.py",
    "test_job_faults.py",
    "test_run_priority.py",
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark the tests that use the Chromium fixtures ``browser``; order the files
    longest first (:data:`HEAVY_FIRST`), keeping each file's own order (the same order
    in every xdist process, as xdist requires)."""
    for item in items:
        if {"page", "browser"} & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.browser)  # the dashboard's Chromium fixtures
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    order = {id(item): n for n, item in enumerate(items)}
    items.sort(key=lambda it: (rank.get(Path(str(it.fspath)).name, len(rank)), order[id(it)]))


@pytest.fixture(scope="session")
def sample_root(tmp_path_factory: pytest.TempPathFactory):
    """A generated sample: ``SampleInfo`` with ``root``, ``dataset_root``, ``smpl_dir``."""
    from farm.sample import write_sample

    out: Path = tmp_path_factory.mktemp("sample")
    return write_sample(
        out, n_frames=SAMPLE_FRAMES, width=SAMPLE_WIDTH, height=SAMPLE_HEIGHT, seed=0
    )


@pytest.fixture(scope="session")
def sample60(tmp_path_factory: pytest.TempPathFactory):
    """The sample with 60 frames: long enough for 48-frame follow-ups. Read-only."""
    from farm.sample import write_sample

    return write_sample(
        tmp_path_factory.mktemp("sample60"), n_frames=60, width=SAMPLE_WIDTH, height=SAMPLE_HEIGHT
    )


@pytest.fixture(scope="session")
def bed_sample(tmp_path_factory: pytest.TempPathFactory):
    """The sample's two patients in bed, 8 frames at 180 x 320. Read-only."""
    from farm.sample import write_sample

    return write_sample(
        tmp_path_factory.mktemp("bed-sample"), n_frames=8, width=180, height=320, scenes="bed"
    )


@pytest.fixture(scope="session")
def smpl_dir(sample_root) -> Path:
    """The sample's generated SMPL models (SMPL_{NEUTRAL,MALE,FEMALE}.pkl, H36M regressor)."""
    return sample_root.smpl_dir


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """A real redis-server shared by one test module (``EmbeddedRedis``, unix socket);
    ``r`` gives each test a flushed client of it."""
    from farm_testing import start_redis

    srv = start_redis(tmp_path_factory.mktemp("redis"))
    yield srv
    srv.close()


@pytest.fixture()
def r(server: Any) -> Iterator[redis.Redis]:
    c = server.client()
    c.flushall()
    yield c
    c.close()


@pytest.fixture
def redis_server(tmp_path: Path) -> Iterator[object]:
    """A real redis-server of this test's own (``EmbeddedRedis``, unix socket)."""
    from farm_testing import start_redis

    srv = start_redis(tmp_path / "redis")
    yield srv
    srv.close()
