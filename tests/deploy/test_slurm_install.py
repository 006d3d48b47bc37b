"""The Slurm cluster's production install: deploy/slurm/install.sh run with a stand-in
python that records its calls (torch's CPU build first, then the project, no extras),
and every install command of the Slurm path and the docs.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

from deploy_testing import (
    CPU_TORCH_INDEX,
    DOCKER,
    INSTALL,
    ROOT,
    SBATCH,
    SLURM_README,
    dockerfile_instructions,
    logical_shell_lines,
    markdown_code,
    pyproject_pin,
    readme_deployment_section,
)
from farm_testing import run

STUB_PYTHON = """#!{python}
# Stand-in for python3.11 and the venv's python: records each call; `-m venv DIR`
# makes DIR/bin/python (this stub) and DIR/bin/farm; `-c CODE` succeeds unless CODE
# contains $STUB_FAIL_CODE.
import json, os, sys
with open(os.environ["STUB_LOG"], "a") as log:
    log.write(json.dumps({{"exe": sys.argv[0], "argv": sys.argv[1:]}}) + "\\n")
args = sys.argv[1:]
if args[:2] == ["-m", "venv"]:
    bin_dir = os.path.join(args[2], "bin")
    os.makedirs(bin_dir, exist_ok=True)
    os.symlink(os.path.realpath(sys.argv[0]), os.path.join(bin_dir, "python"))
    with open(os.path.join(bin_dir, "farm"), "w") as farm:
        farm.write("#!/bin/sh\\nexit 0\\n")
    os.chmod(os.path.join(bin_dir, "farm"), 0o755)
fail = os.environ.get("STUB_FAIL_CODE")
if args[:1] == ["-c"] and fail and fail in args[1]:
    sys.exit(1)
"""


def run_install(
    tmp_path: Path, **extra: str
) -> tuple[subprocess.CompletedProcess[str], list[list[str]]]:
    tmp_path.mkdir(parents=True, exist_ok=True)
    stub = tmp_path / "python3.11"
    stub.write_text(STUB_PYTHON.format(python=sys.executable))
    stub.chmod(0o755)
    log = tmp_path / "python-calls.jsonl"
    env = {
        "PATH": os.environ.get("PATH", "/usr/bin:/bin"),
        "HOME": str(tmp_path),
        "PYTHON": str(stub),
        "FARM_HOME": str(ROOT),
        "FARM_VENV": str(tmp_path / "venv"),
        "STUB_LOG": str(log),
        **extra,
    }
    result = run(["bash", str(INSTALL)], env=env)
    calls = (
        [json.loads(line)["argv"] for line in log.read_text().splitlines()] if log.exists() else []
    )
    return result, calls


def pip_installs(calls: list[list[str]]) -> list[list[str]]:
    """The arguments after `pip install` of each pip call."""
    return [c[3:] for c in calls if c[:3] == ["-m", "pip", "install"]]


def test_install_sh_is_a_production_install(tmp_path: Path) -> None:
    result, calls = run_install(tmp_path)
    assert result.returncode == 0, result.stderr
    assert calls[0] == ["-m", "venv", str(tmp_path / "venv")]
    installs = [i for i in pip_installs(calls) if i != ["--upgrade", "pip"]]
    torch = f"torch=={pyproject_pin('torch')}"
    # First torch alone, the CPU build from PyTorch's index; then the project.
    assert installs[0] == [torch, "--index-url", CPU_TORCH_INDEX], installs
    assert installs[1:] == [[str(ROOT)]], installs
    for args in installs:
        assert not any("[" in a for a in args), f"an extra is installed: {args}"
        assert "-e" not in args and "--editable" not in args, args
    checks = [c[1] for c in calls if c[:1] == ["-c"]]
    assert any("torch.version.cuda" in code for code in checks), "no check for a CUDA torch"
    assert any("import bpy" in code for code in checks), "no check that bpy loads"


def dockerfile_bpy_libs() -> set[str]:
    runs = " ".join(
        r for w, r in dockerfile_instructions(DOCKER / "worker.Dockerfile") if w == "RUN"
    )
    libs = {w for w in runs.split() if re.fullmatch(r"lib[a-z0-9.+-]+", w)}
    assert {
        "libx11-6",
        "libxrender1",
        "libxxf86vm1",
        "libxfixes3",
        "libxi6",
        "libxkbcommon0",
        "libsm6",
        "libgl1",
        "libegl1",
    } <= libs, libs
    return libs


def test_install_sh_names_the_libraries_bpy_needs(tmp_path: Path) -> None:
    """Where bpy does not load, the script says which packages the nodes lack."""
    result, _ = run_install(tmp_path, STUB_FAIL_CODE="import bpy")
    assert result.returncode != 0
    assert "bpy does not load" in result.stderr
    for lib in dockerfile_bpy_libs():
        assert lib in result.stderr, f"{lib} is not named"
    cuda, _ = run_install(tmp_path / "cuda", STUB_FAIL_CODE="torch.version.cuda")
    assert cuda.returncode != 0 and "CUDA build" in cuda.stderr


def test_install_sh_matches_the_project_and_the_image() -> None:
    text = INSTALL.read_text()
    m = re.search(r"^TORCH_VERSION=(\S+)$", text, re.M)
    assert m and m.group(1) == pyproject_pin("torch")
    m = re.search(r'^BPY_SYSTEM_LIBS="([^"]+)"$', text, re.M)
    assert m and set(m.group(1).split()) == dockerfile_bpy_libs()
    # The how-to lists the same Debian packages as the worker image.
    readme = SLURM_README.read_text()
    (apt,) = [line for line in readme.splitlines() if line.strip().startswith("apt-get install")]
    assert set(apt.split()[2:]) == dockerfile_bpy_libs()


def test_cluster_install_commands_are_production_installs() -> None:
    """No install command of the Slurm path installs the test extra, and each that
    installs torch takes the CPU build from PyTorch's index, before the project.
    (install.sh itself is run above, with a stand-in python recording its calls.)"""
    section, _ = readme_deployment_section()
    sources = {
        "deploy/slurm/README.md": "\n".join(
            code for _, code in markdown_code(SLURM_README.read_text())
        ),
        "README.md": "\n".join(code for _, code in markdown_code(section)),
        "deploy/slurm/farm-workers.sbatch": SBATCH.read_text(),
    }
    seen_torch = False
    for where, text in sources.items():
        for _, line in logical_shell_lines(text):
            assert "scripts/setup.sh" not in line, (
                f"{where}: the cluster runs deploy/slurm/install.sh, not the developer set-up"
            )
            if not re.search(r"\bpip\b.*\binstall\b", line):
                continue
            assert "[test" not in line and ".[" not in line, f"{where}: test extras: {line}"
            args = line.split()
            if any(a.strip("\"'").startswith("torch") for a in args):
                seen_torch = True
                assert f"--index-url {CPU_TORCH_INDEX}" in line or (
                    f"--extra-index-url {CPU_TORCH_INDEX}" in line
                ), f"{where}: torch without the CPU index: {line}"
    assert seen_torch
    slurm_code = sources["deploy/slurm/README.md"]
    assert "bash deploy/slurm/install.sh" in slurm_code
    assert slurm_code.index("--index-url " + CPU_TORCH_INDEX) < slurm_code.index("pip install .")
