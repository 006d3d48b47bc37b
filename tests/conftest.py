"""Shared fixtures and the suite's shape.

Fixtures (what is expensive and read-only is made once per pytest process):

- ``sample_root``: one small generated sample (3DPW layout + SMPL models), written once
  with :func:`farm.sample.write_sample`; its :class:`~farm.sample.SampleInfo` has
  ``dataset_root``, ``smpl_dir`` and the sequences. Read-only: copy files before
  damaging them.
- ``sample60``: the same sample with 60 frames, long enough for the 48-frame restart
  rule's follow-up jobs (the farm-run, fault, S3 and shutdown tests share it).
- ``redis_server``: a real redis-server of the test's own (an embedded one on a unix
  socket under the test's tmp folder: about 10 ms to start, nothing shared between
  tests, so no test sees another's keys or workers).

The suite runs in parallel (pytest-xdist, ``-n`` and ``--dist loadfile`` in
pyproject.toml): each test file runs whole in one pytest process, so a module fixture
(a finished farm run that many tests read) is made once. Every port (``free_port``),
socket and folder (``tmp_path``) is per test, so files never collide. The heaviest
files are handed out first (:data:`HEAVY_FIRST`), so that the run does not end with
one long file on one process while the others idle.

Markers say what a test needs (pyproject.toml lists them): ``blender``, ``redis``,
``browser``, ``cluster``, ``slow``; ``smoke`` marks the few real end-to-end tests the
quick tier keeps (README: "The quick tier").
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
