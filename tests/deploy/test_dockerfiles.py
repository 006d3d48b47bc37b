"""The Dockerfiles: hadolint, the worker image's Python and driver capabilities, bases
pinned by digest, pip installing only the hash-locked requirements, no PPA, the entry
point and user each image starts with, and a control image (no Blender) whose CLI loads.
"""

from __future__ import annotations

import json
import re
import shlex
import sys
import textwrap
from pathlib import Path

import pytest
from deploy_testing import DOCKER, DOCKERFILES, ROOT, dockerfile_instructions, exec_form
from farm_testing import run, tool


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda p: p.name)
def test_dockerfile_passes_hadolint(dockerfile: Path) -> None:
    result = run([tool("hadolint"), "--no-color", str(dockerfile)])
    assert result.returncode == 0, f"hadolint {dockerfile.name}:\n{result.stdout}{result.stderr}"


def test_hadolint_really_lints(tmp_path: Path) -> None:
    """A Dockerfile with known faults fails, so a pass above means something."""
    bad = tmp_path / "Dockerfile"
    bad.write_text("FROM ubuntu\nRUN apt-get install curl\nCMD farm worker\n")
    result = run([tool("hadolint"), "--no-color", str(bad)])
    assert result.returncode != 0
    for rule in ("DL3006", "DL3008", "DL3025"):
        assert rule in result.stdout, result.stdout


def dockerfile_arg(path: Path, name: str) -> str:
    for word, rest in dockerfile_instructions(path):
        if word == "ARG" and rest.startswith(f"{name}="):
            return rest.split("=", 1)[1]
    raise AssertionError(f"{path.name}: no ARG {name}=...")


def test_worker_image_is_python_311_with_the_driver_capabilities() -> None:
    """Python comes from the official image, CUDA/OptiX from the host's driver."""
    worker = DOCKER / "worker.Dockerfile"
    base = dockerfile_arg(worker, "PYTHON_IMAGE")
    assert re.fullmatch(r"python:3\.11(\.\d+)?-slim-bookworm@sha256:[0-9a-f]{64}", base), base
    instr = dockerfile_instructions(worker)
    runs = " ".join(rest for word, rest in instr if word == "RUN")
    assert "python -m venv /opt/venv" in runs
    env = " ".join(rest for word, rest in instr if word == "ENV")
    caps = re.search(r"NVIDIA_DRIVER_CAPABILITIES=(\S+)", env)
    assert caps, "NVIDIA_DRIVER_CAPABILITIES not set"
    # Cycles loads the driver's libcuda (`compute`) and libnvoptix (`graphics`), which
    # the container toolkit mounts only for those capabilities; nvidia-smi is `utility`.
    assert {"compute", "utility", "graphics"} <= set(caps.group(1).split(","))
    assert "FARM_DEVICE=optix" in env and "FARM_GPU=0" in env
    # The lock (CPU torch, bpy and the rest) first, then the project.
    assert runs.index("-r /tmp/worker.lock.txt") < runs.index("--no-build-isolation .")


DIGEST_REF = re.compile(r"[a-z0-9][a-z0-9._/-]*:[A-Za-z0-9][A-Za-z0-9._-]*@sha256:[0-9a-f]{64}")


def resolved_froms(path: Path) -> list[str]:
    """Each FROM's image, with ${ARG} replaced by the ARG's default."""
    args: dict[str, str] = {}
    froms = []
    for word, rest in dockerfile_instructions(path):
        if word == "ARG" and "=" in rest:
            name, value = rest.split("=", 1)
            args[name] = value.strip("\"'")
        elif word == "FROM":
            image = rest.split()[0]
            froms.append(re.sub(r"\$\{?(\w+)\}?", lambda m: args.get(m[1], m[0]), image))
    return froms


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda p: p.name)
def test_dockerfile_bases_are_pinned_by_digest(dockerfile: Path) -> None:
    """FROM name:tag@sha256:..., from an ARG an operator can override; the tag stays
    for people, the digest makes the build."""
    froms = resolved_froms(dockerfile)
    assert froms
    for image in froms:
        assert DIGEST_REF.fullmatch(image), f"{dockerfile.name}: FROM {image} has no digest"
    raw_froms = [rest for word, rest in dockerfile_instructions(dockerfile) if word == "FROM"]
    assert all(r.startswith("${") for r in raw_froms), "the base must be a build ARG"


def test_the_digest_check_really_checks(tmp_path: Path) -> None:
    bad = tmp_path / "Dockerfile"
    bad.write_text("ARG BASE=python:3.11-slim-bookworm\nFROM ${BASE}\n")
    assert not DIGEST_REF.fullmatch(resolved_froms(bad)[0])
    bad.write_text("FROM python@sha256:" + "0" * 64 + "\n")
    assert not DIGEST_REF.fullmatch(resolved_froms(bad)[0]), "a digest without its tag"


def pip_install_problems(path: Path) -> list[str]:
    """Each `pip install` in a Dockerfile's RUNs must install a COPYed lock with
    --require-hashes --no-deps, or the project itself (`.`) with --no-deps
    --no-build-isolation after a lock; nothing else may be resolved or fetched."""
    problems = []
    copied: set[str] = set()
    locked = False
    for word, rest in dockerfile_instructions(path):
        if word == "COPY":
            parts = [p for p in rest.split() if not p.startswith("--")]
            if len(parts) == 2 and parts[0].startswith("docker/requirements/"):
                copied.add(parts[1])
        if word != "RUN":
            continue
        for command in re.split(r"&&|\|\||;", rest):
            args = shlex.split(command)
            if "pip" not in args[:3] or "install" not in args:
                continue
            where = f"{path.name}: {command.strip()}"
            if any(a.startswith(("--index-url", "--extra-index-url", "-i", "-f")) for a in args):
                problems.append(f"{where}: names an index")
            targets = [a for a in args[args.index("install") + 1 :] if not a.startswith("-")]
            lock = [args[i + 1] for i, a in enumerate(args[:-1]) if a in ("-r", "--requirement")]
            if lock:
                if not all(f in copied and f.endswith(".lock.txt") for f in lock):
                    problems.append(f"{where}: -r of a file that is not a COPYed lock")
                if not {"--require-hashes", "--no-deps"} <= set(args):
                    problems.append(f"{where}: without --require-hashes --no-deps")
                if set(targets) - set(lock):
                    problems.append(f"{where}: installs {set(targets) - set(lock)} besides")
                locked = True
            elif targets == ["."]:
                if not {"--no-deps", "--no-build-isolation"} <= set(args) or not locked:
                    problems.append(
                        f"{where}: the project without --no-deps "
                        "--no-build-isolation after the lock"
                    )
            else:
                problems.append(f"{where}: not from the lock")
    if not locked:
        problems.append(f"{path.name}: installs no lock")
    return problems


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda p: p.name)
def test_dockerfile_pip_installs_only_the_lock(dockerfile: Path) -> None:
    problems = pip_install_problems(dockerfile)
    assert not problems, "\n".join(problems)
    image = dockerfile.name.split(".")[0]
    assert f"docker/requirements/{image}.lock.txt" in dockerfile.read_text()


def test_the_pip_install_check_really_checks(tmp_path: Path) -> None:
    bad = tmp_path / "Dockerfile"
    for body in [
        'RUN pip install "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu',
        "RUN pip install --no-cache-dir .",
        "COPY docker/requirements/w.lock.txt /tmp/w.lock.txt\n"
        "RUN pip install --no-deps -r /tmp/w.lock.txt",
        "RUN pip install --require-hashes --no-deps -r requirements.txt",
        "COPY docker/requirements/w.lock.txt /tmp/w.lock.txt\n"
        "RUN pip install --require-hashes --no-deps -r /tmp/w.lock.txt rich",
    ]:
        bad.write_text(f"FROM x\n{body}\n")
        assert pip_install_problems(bad), body


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda p: p.name)
def test_dockerfile_adds_no_apt_repository(dockerfile: Path) -> None:
    """Debian's own archive only: a PPA (add-apt-repository, deadsnakes) is a moving,
    third-party source that two builds of one tag may see differently."""
    runs = " ".join(r for w, r in dockerfile_instructions(dockerfile) if w == "RUN")
    for needle in ("add-apt-repository", "ppa:", "software-properties-common",
                   "sources.list", "apt-key", "deadsnakes"):  # fmt: skip
        assert needle not in runs, f"{dockerfile.name}: {needle}"


@pytest.mark.parametrize(
    ("dockerfile", "mode"),
    [(DOCKER / "worker.Dockerfile", "worker"), (DOCKER / "control.Dockerfile", "dashboard")],
    ids=["worker", "control"],
)
def test_images_start_the_entrypoint(dockerfile: Path, mode: str) -> None:
    instr = dict(dockerfile_instructions(dockerfile))
    assert exec_form(instr["ENTRYPOINT"]) == [
        "/usr/bin/tini",
        "--",
        "/usr/local/bin/farm-entrypoint.sh",
    ]
    assert exec_form(instr["CMD"]) == [mode]
    assert re.fullmatch(r"\d+:\d+", instr["USER"]), "USER must be numeric for runAsNonRoot"
    assert instr["USER"].split(":")[0] != "0"


BLOCK_BPY = textwrap.dedent(
    """
    import importlib.abc, io, json, sys
    from contextlib import redirect_stdout

    class NoBlender(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name == "bpy" or name.startswith("bpy."):
                raise ImportError("bpy is not installed in the control image")
            return None

    sys.meta_path.insert(0, NoBlender())
    import typer.main
    from farm.cli import app

    cmd = typer.main.get_command(app)
    names = sorted(cmd.list_commands(cmd.context_class(cmd)))
    failures = []
    for args in [["--help"]] + [[name, "--help"] for name in names]:
        try:
            with redirect_stdout(io.StringIO()):
                cmd.main(args, prog_name="farm", standalone_mode=False)
        except SystemExit as exc:
            if exc.code not in (0, None):
                failures.append(f"farm {' '.join(args)}: exit {exc.code}")
        except Exception as exc:
            if type(exc).__name__ != "Exit" or getattr(exc, "exit_code", 0) != 0:
                failures.append(f"farm {' '.join(args)}: {type(exc).__name__}: {exc}")
    print(json.dumps({"commands": names, "failures": failures}))
    """
)


def test_the_cli_works_without_blender() -> None:
    """The control image has no bpy: every command must load and show its help."""
    result = run([sys.executable, "-c", BLOCK_BPY], cwd=ROOT)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["commands"], "the farm CLI has no commands"
    assert not report["failures"], "without bpy:\n" + "\n".join(report["failures"])
