"""The images' hash-locked requirements (docker/requirements/): every dependency of
pyproject.toml locked in its range with a sha256 hash, torch the CPU wheel, the control
lock the worker lock without bpy, and docker/lock_requirements.py that writes them.
"""

from __future__ import annotations

import importlib.util
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from deploy_testing import CPU_TORCH_INDEX, DOCKER, ROOT, pyproject_pin

LOCK_DIR = DOCKER / "requirements"
LOCKS = {"worker": LOCK_DIR / "worker.lock.txt", "control": LOCK_DIR / "control.lock.txt"}
#: Distributions only the worker image has (control.lock.txt leaves them out).
RENDER_ONLY = {"bpy"}


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


@dataclass
class Locked:
    """One requirement of a lock file: ``name==version`` or ``name @ url``."""

    name: str
    version: str
    url: str | None
    hashes: list[str]


def parse_lock(text: str) -> tuple[dict[str, Locked], list[str]]:
    """The requirements of a ``--generate-hashes`` lock, and what is wrong with its form:
    a line that belongs to no requirement, a requirement without a sha256 --hash, a
    requirement that is neither pinned with == nor a URL to a wheel."""
    entries: dict[str, Locked] = {}
    problems: list[str] = []
    current: Locked | None = None
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        body = line.removesuffix("\\").strip()
        if not raw[0].isspace():
            pinned = re.fullmatch(r"([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;]+)", body)
            url = re.fullmatch(r"([A-Za-z0-9][A-Za-z0-9._-]*) @ (https://\S+\.whl)", body)
            if pinned:
                current = Locked(canonical(pinned[1]), pinned[2], None, [])
            elif url:
                file_version = url[2].rsplit("/", 1)[1].split("-")[1].replace("%2B", "+")
                current = Locked(canonical(url[1]), file_version, url[2], [])
            else:
                problems.append(f"line {number}: neither NAME==VERSION nor NAME @ URL: {line}")
                current = None
                continue
            if current.name in entries:
                problems.append(f"line {number}: {current.name} locked twice")
            entries[current.name] = current
        elif re.fullmatch(r"--hash=sha256:[0-9a-f]{64}", body) and current is not None:
            current.hashes.append(body.split(":", 1)[1])
        else:
            problems.append(f"line {number}: not a --hash=sha256 of a requirement: {line}")
    problems += [f"{e.name}: no --hash" for e in entries.values() if not e.hashes]
    return entries, problems


def pyproject_requirements() -> tuple[list[str], list[str]]:
    import tomllib

    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return data["project"]["dependencies"], data["build-system"]["requires"]


def lock_problems(text: str, image: str) -> list[str]:
    """Why a lock does not install pyproject.toml's dependencies for ``image``: a
    declared dependency missing or locked at a version outside its range, torch not
    the CPU wheel of the pinned version, a CUDA wheel, bpy in the control lock."""
    from packaging.requirements import Requirement

    entries, problems = parse_lock(text)
    dependencies, build_requires = pyproject_requirements()
    for spec in [*dependencies, *build_requires]:
        req = Requirement(spec)
        name = canonical(req.name)
        if image == "control" and name in RENDER_ONLY:
            if name in entries:
                problems.append(f"{name} is render-only, but the control lock has it")
            continue
        if name not in entries:
            problems.append(f"{spec}: not in the lock")
        elif not req.specifier.contains(entries[name].version, prereleases=True):
            problems.append(f"{spec}: the lock has {name} {entries[name].version}")
    torch = entries.get("torch")
    if torch is not None:
        cpu_wheel = f"{CPU_TORCH_INDEX}/torch-{pyproject_pin('torch')}%2Bcpu-cp311-cp311-"
        if not (torch.url or "").startswith(cpu_wheel) or len(torch.hashes) != 1:
            problems.append(f"torch is not the CPU wheel {cpu_wheel}... with one hash: {torch}")
    problems += [f"{n}: a CUDA wheel" for n in entries if n.startswith("nvidia-")]
    return problems


@pytest.mark.parametrize("image", sorted(LOCKS))
def test_lock_agrees_with_pyproject(image: str) -> None:
    """Every declared dependency is locked, in its range and with a sha256 --hash."""
    assert LOCKS[image].is_file(), f"no {LOCKS[image].relative_to(ROOT)}"
    text = LOCKS[image].read_text()
    problems = lock_problems(text, image)
    assert not problems, "\n".join(problems)
    assert "python docker/lock_requirements.py" in text, "the lock does not say how it is made"


def test_control_lock_is_the_worker_lock_without_bpy() -> None:
    worker, _ = parse_lock(LOCKS["worker"].read_text())
    control, _ = parse_lock(LOCKS["control"].read_text())
    assert set(worker) >= RENDER_ONLY and not RENDER_ONLY & set(control)
    assert set(control) < set(worker), set(control) - set(worker)
    for name, entry in control.items():
        assert (entry.version, entry.url) == (worker[name].version, worker[name].url), name
    # The export computes SMPL joints with smplx, on torch.
    assert {"smplx", "torch"} <= set(control)
    setup = (ROOT / "scripts" / "setup.sh").read_text()
    assert f"torch=={pyproject_pin('torch')}" in setup, "scripts/setup.sh installs another torch"


def test_the_lock_check_really_checks() -> None:
    """A lock that misses a hash, a dependency or a range, or has PyPI's torch, fails."""
    good = LOCKS["control"].read_text()
    assert not lock_problems(good, "control")
    unhashed = re.sub(r"^(celery==\S+) \\\n(    --hash=\S+( \\)?\n)+", r"\1\n", good, flags=re.M)
    assert any("celery: no --hash" in p for p in lock_problems(unhashed, "control"))
    missing = re.sub(r"^redis==\S+ \\\n(    --hash=\S+( \\)?\n)+", "", good, flags=re.M)
    assert any(p.startswith("redis>=") for p in lock_problems(missing, "control"))
    old = re.sub(r"^numpy==\S+", "numpy==2.1.0", good, flags=re.M)
    assert any("the lock has numpy 2.1.0" in p for p in lock_problems(old, "control"))
    cuda = re.sub(r"^torch @ \S+", "torch==2.13.0", good, flags=re.M)
    assert any("not the CPU wheel" in p for p in lock_problems(cuda, "control"))
    with_bpy = good + "bpy==5.0.1 \\\n    --hash=sha256:" + "0" * 64 + "\n"
    assert any("render-only" in p for p in lock_problems(with_bpy, "control"))
    loose = good + "rich>=13\n"
    assert any("neither NAME==VERSION" in p for p in lock_problems(loose, "control"))


def load_lock_script() -> Any:
    spec = importlib.util.spec_from_file_location(
        "lock_requirements", DOCKER / "lock_requirements.py"
    )
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def fake_torch_wheel(where: Path, version: str, requires: list[str]) -> Path:
    import zipfile

    wheel = where / f"torch-{version}+cpu-cp311-cp311-manylinux_2_28_x86_64.whl"
    with zipfile.ZipFile(wheel, "w") as zf:
        metadata = "".join(f"Requires-Dist: {r}\n" for r in requires)
        zf.writestr(f"torch-{version}+cpu.dist-info/METADATA", f"Name: torch\n{metadata}")
    return wheel


def test_lock_script_takes_only_the_cpu_torch(tmp_path: Path) -> None:
    """lock_requirements.py refuses a CUDA wheel and publishes torch by its CPU-index URL."""
    module = load_lock_script()
    version = pyproject_pin("torch")
    cpu = fake_torch_wheel(tmp_path, version, ["filelock", "sympy>=1.13.3"])
    module.check_cpu_wheel(cpu, version)
    (tmp_path / "cuda").mkdir()
    cuda = fake_torch_wheel(tmp_path / "cuda", version, ["nvidia-cublas-cu12; extra == 'x'"])
    with pytest.raises(SystemExit, match="not a CPU build"):
        module.check_cpu_wheel(cuda, version)
    with pytest.raises(SystemExit, match="expected torch-"):
        module.check_cpu_wheel(cpu, "0.0.1")
    sha = "a" * 64
    uv_out = f"torch @ {cpu.as_uri()} \\\n    --hash=sha256:{sha}\n    # via -r worker.in\n"
    published = module.publish(uv_out, cpu, "worker", sha)
    entries, problems = parse_lock(published)
    assert not problems
    assert entries["torch"].url == f"{CPU_TORCH_INDEX}/torch-{version}%2Bcpu-{cpu.name[-37:]}"
    assert "# via pyproject.toml" in published and "file:" not in published


def test_lock_script_names_the_broken_pyproject(tmp_path: Path) -> None:
    module = load_lock_script()
    bad = tmp_path / "pyproject.toml"
    bad.write_text("[project]\nname = 'x'\n")
    with pytest.raises(SystemExit, match=r"pyproject\.toml: cannot read \[project\]\.dependencies"):
        module.read_pyproject(bad)
