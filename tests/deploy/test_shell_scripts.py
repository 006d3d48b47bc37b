"""The deployment's shell scripts pass ``bash -n``/``sh -n`` and shellcheck, and are
executable.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from deploy_testing import SHELL_SCRIPTS
from farm_testing import run, tool


@pytest.mark.parametrize("script", SHELL_SCRIPTS, ids=lambda p: p.name)
def test_shell_script_syntax_and_shellcheck(script: Path) -> None:
    shell = "bash" if script.read_text().startswith("#!/bin/bash") else "sh"
    syntax = run([shell, "-n", str(script)])
    assert syntax.returncode == 0, syntax.stderr
    lint = run([tool("shellcheck"), "--shell", shell, "--severity", "style", str(script)])
    assert lint.returncode == 0, lint.stdout
    assert os.access(script, os.X_OK), f"{script.name} is not executable"


def test_shellcheck_really_lints(tmp_path: Path) -> None:
    bad = tmp_path / "bad.sh"
    bad.write_text("#!/bin/bash\nrm -rf $1/*\n")
    assert run([tool("shellcheck"), str(bad)]).returncode != 0
