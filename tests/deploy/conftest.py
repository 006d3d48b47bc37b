"""Fixtures of the deployment tests: the compose file as Docker Compose resolves it, and
a stand-in ``farm`` on PATH that records how it was started (:mod:`stub_farm`)."""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from farm_testing import compose_config
from stub_farm import STUB_FARM, Stub


@pytest.fixture(scope="module")
def compose(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return compose_config(tmp_path_factory.mktemp("compose"))


@pytest.fixture
def stub(tmp_path: Path) -> Iterator[Stub]:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    farm = bin_dir / "farm"
    farm.write_text(STUB_FARM.format(python=sys.executable))
    farm.chmod(0o755)
    yield Stub(bin_dir=bin_dir, out=tmp_path / "farm-run")
    # A script under test that failed to stop its workers leaves them running: end
    # every stand-in this test started (found by its record, checked by its argv).
    for record in tmp_path.rglob("farm-run.*.json"):
        pid = int(record.name.split(".")[-2])
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            continue
        if str(tmp_path).encode() in cmdline:
            os.kill(pid, signal.SIGKILL)
