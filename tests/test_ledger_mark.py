"""One output root, one ledger: ``farm submit`` marks the root with its ledger's id
and refuses a root another ledger (another Redis, or this one restarted empty) has
marked, unless told to take it over. Real Redis servers, the real CLI."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest
from farm_testing import FARM, FAST, ROOT, SOLO, start_redis

from farm.sample import SampleInfo
from farm.storage.ledger_mark import LEDGER_MARK_REL

pytestmark = [pytest.mark.redis]


def _submit(sample: SampleInfo, out: Path, url: str, *extra: str) -> subprocess.CompletedProcess:
    cmd = [*FARM, "submit", str(sample.dataset_root), "--smpl", str(sample.smpl_dir),
           "--out", str(out), "--redis", url, "--run", "marked", "--sequence", SOLO,
           "--frames", "2", *extra]  # fmt: skip
    env = {**os.environ, **FAST.as_env()}
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


def test_a_second_ledger_on_one_output_root_is_refused(
    sample_root: SampleInfo, tmp_path: Path
) -> None:
    a = start_redis(tmp_path / "a")
    b = start_redis(tmp_path / "b")
    out = tmp_path / "out"
    try:
        first = _submit(sample_root, out, a.url)
        assert first.returncode == 0, first.stdout + first.stderr
        mark = json.loads((out / LEDGER_MARK_REL).read_text())
        again = _submit(sample_root, out, a.url)  # the same ledger: idempotent
        assert again.returncode == 0, again.stderr
        other = _submit(sample_root, out, b.url)
        assert other.returncode != 0
        said = other.stdout + other.stderr
        assert "is the output root of another ledger" in said, said
        assert mark["ledger_id"] in said and "--take-over-output-root" in said
        assert not b.client().keys("*:job:*"), "the refused ledger planned jobs"
        # The first ledger restarted empty is another ledger too.
        a.client().flushall()
        wiped = _submit(sample_root, out, a.url)
        assert wiped.returncode != 0 and "another ledger" in wiped.stdout + wiped.stderr
        taken = _submit(sample_root, out, a.url, "--take-over-output-root")
        assert taken.returncode == 0, taken.stderr
        now = json.loads((out / LEDGER_MARK_REL).read_text())
    finally:
        a.close()
        b.close()
    assert now["ledger_id"] != mark["ledger_id"] and now["replaces"] == mark["ledger_id"]
    assert "password" not in json.dumps(now)
