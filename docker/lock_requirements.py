"""Regenerate the images' hash-locked requirements from pyproject.toml.

Why: `pip install .` in an image resolves pyproject.toml's ranges on the day of the
build, so two boxes building tag 0.1.0 a week apart get different dependencies. The
images instead install ``docker/requirements/worker.lock.txt`` (everything) and
``control.lock.txt`` (everything but bpy) with ``pip install --require-hashes
--no-deps``, and this script is the one way those files are made:

    python3 -m venv /tmp/lockvenv && /tmp/lockvenv/bin/pip install uv
    python docker/lock_requirements.py --uv /tmp/lockvenv/bin/uv [--torch-wheel PATH]

It resolves for the images' platform (CPython 3.11, Linux x86_64, manylinux_2_28,
wheels only: no sdist is ever built in an image) against PyPI, with every file's
sha256 as PyPI publishes it (``uv pip compile --generate-hashes``). torch is the
exception: PyPI's Linux torch wheel is the CUDA build (several GB of nvidia-* wheels
the farm never uses), so the lock pins the CPU wheel from PyTorch's own index by its
exact URL and the sha256 of that file. Without ``--torch-wheel`` the wheel is
downloaded from that index; with it, the given file is used (it must be that same
CPU wheel: its name is checked, and its metadata must require no nvidia-* package).
The control lock is resolved with the worker lock as constraints, so each package
that both images have is the same version in both.
"""

from __future__ import annotations

import argparse
import hashlib
import re
import subprocess
import sys
import tempfile
import tomllib
import zipfile
from pathlib import Path
from urllib.parse import quote

ROOT = Path(__file__).resolve().parents[1]
LOCK_DIR = ROOT / "docker" / "requirements"
WORKER_LOCK = LOCK_DIR / "worker.lock.txt"
CONTROL_LOCK = LOCK_DIR / "control.lock.txt"

#: PyTorch's index of CPU-only wheels (the same one scripts/setup.sh and
#: deploy/slurm/install.sh install torch from).
TORCH_CPU_INDEX = "https://download.pytorch.org/whl/cpu"
#: The images' interpreter and platform: python:3.11 (Debian bookworm, glibc 2.36).
PYTHON_VERSION = "3.11"
PYTHON_PLATFORM = "x86_64-manylinux_2_28"
#: Distributions that only the Blender process on a worker imports.
RENDER_ONLY = frozenset({"bpy"})
COMPILE_COMMAND = "python docker/lock_requirements.py"


def normalise(name: str) -> str:
    """PEP 503 normalised distribution name, so that `Jinja2` and `jinja2` compare equal."""
    return re.sub(r"[-_.]+", "-", name).lower()


def requirement_name(requirement: str) -> str:
    """The normalised distribution name a PEP 508 requirement string starts with."""
    match = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", requirement)
    if match is None:
        raise ValueError(f"cannot read a distribution name from {requirement!r}")
    return normalise(match.group(1))


def read_pyproject(path: Path) -> tuple[list[str], list[str]]:
    """``[project].dependencies`` and ``[build-system].requires`` of ``path``.

    The build requirements are locked too: the images build the project with
    ``--no-build-isolation``, so that pip fetches no unlocked setuptools for it.
    """
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
        dependencies = data["project"]["dependencies"]
        build_requires = data["build-system"]["requires"]
    except (OSError, tomllib.TOMLDecodeError, KeyError) as e:
        what = "[project].dependencies or [build-system].requires"
        raise SystemExit(f"{path}: cannot read {what} ({e})") from None
    for value in (dependencies, build_requires):
        if not isinstance(value, list) or not all(isinstance(d, str) for d in value):
            raise SystemExit(f"{path}: dependencies must be lists of strings")
    return list(dependencies), list(build_requires)


def torch_pin(dependencies: list[str]) -> str:
    """The version in pyproject.toml's ``torch==VERSION``; the lock needs an exact one."""
    for dep in dependencies:
        match = re.fullmatch(r"torch\s*==\s*([^\s;,]+)", dep.strip())
        if match:
            return match.group(1)
    raise SystemExit("pyproject.toml must pin torch==VERSION (the CPU wheel is locked by file)")


def torch_wheel_name(version: str) -> str:
    """The file name of the CPU wheel of ``version`` for CPython 3.11 on Linux x86_64."""
    return f"torch-{version}+cpu-cp311-cp311-manylinux_2_28_x86_64.whl"


def check_cpu_wheel(wheel: Path, version: str) -> None:
    """Refuse a wheel that is not the CPU build of the pinned torch (a CUDA build
    requires nvidia-* wheels, which would otherwise land in the lock unnoticed)."""
    if wheel.name != torch_wheel_name(version):
        raise SystemExit(f"{wheel}: expected {torch_wheel_name(version)}")
    with zipfile.ZipFile(wheel) as zf:
        metadata = zf.read(f"torch-{version}+cpu.dist-info/METADATA").decode()
    cuda = [line for line in metadata.splitlines() if re.match(r"Requires-Dist:\s*nvidia-", line)]
    if cuda:
        raise SystemExit(f"{wheel}: not a CPU build, it requires {cuda[0]}")


def download_torch(version: str, dest: Path) -> Path:
    """Fetch the CPU wheel from PyTorch's index with pip, for the images' platform."""
    subprocess.run(
        [
            sys.executable, "-m", "pip", "download", f"torch=={version}+cpu", "--no-deps",
            "--only-binary=:all:", "--platform", "manylinux_2_28_x86_64",
            "--python-version", PYTHON_VERSION, "--implementation", "cp", "--abi", "cp311",
            "--index-url", TORCH_CPU_INDEX, "-d", str(dest),
        ],
        check=True,
    )  # fmt: skip
    return dest / torch_wheel_name(version)


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def compile_lock(uv: str, requirements: list[str], work: Path, name: str, *extra: str) -> str:
    """``uv pip compile`` of ``requirements`` for the images' platform, with hashes."""
    source = work / f"{name}.in"
    source.write_text("\n".join(requirements) + "\n")
    out = work / f"{name}.lock.txt"
    subprocess.run(
        [
            uv, "pip", "compile", source.name, "-o", out.name, "--generate-hashes",
            "--only-binary", ":all:", "--python-version", PYTHON_VERSION,
            "--python-platform", PYTHON_PLATFORM, "--index-url", "https://pypi.org/simple",
            "--custom-compile-command", COMPILE_COMMAND, "--quiet", *extra,
        ],
        check=True,
        cwd=work,
    )  # fmt: skip
    return out.read_text()


def publish(text: str, local_wheel: Path, name: str, wheel_sha: str) -> str:
    """The lock as committed: torch by its URL on PyTorch's index, annotations that
    name pyproject.toml rather than the temporary input file."""
    url = f"{TORCH_CPU_INDEX}/{quote(local_wheel.name)}"
    text, count = re.subn(r"^torch @ file://\S+", f"torch @ {url}", text, flags=re.M)
    if count != 1:
        raise SystemExit(f"{name}: expected one torch @ file:// line from uv, found {count}")
    if f"--hash=sha256:{wheel_sha}" not in text:
        raise SystemExit(f"{name}: uv did not lock torch with the wheel's sha256")
    text = text.replace(f"-r {name}.in", "pyproject.toml")
    text = text.replace("-c worker-pins.txt", "-c worker.lock.txt (its pins as constraints)")
    note = (
        "# torch is the CPU wheel from PyTorch's index, pinned by URL; its --hash is the\n"
        "# sha256 of that file as this script downloaded (or was given) it. Every other\n"
        "# --hash is PyPI's. Install with: pip install --require-hashes --no-deps -r FILE\n"
    )
    return note + text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--uv", default="uv", help="the uv executable (default: uv on PATH)")
    parser.add_argument(
        "--torch-wheel",
        type=Path,
        help="the CPU torch wheel, if PyTorch's index cannot be reached from here",
    )
    args = parser.parse_args(argv)

    dependencies, build_requires = read_pyproject(ROOT / "pyproject.toml")
    version = torch_pin(dependencies)
    LOCK_DIR.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        wheel = args.torch_wheel or download_torch(version, work)
        check_cpu_wheel(wheel, version)
        wheel_sha = sha256(wheel)
        direct = f"torch @ {wheel.resolve().as_uri()}"
        worker_in = [
            direct if requirement_name(d) == "torch" else d for d in dependencies
        ] + build_requires
        worker = compile_lock(args.uv, worker_in, work, "worker")
        # The same versions in the control image: the worker's pins as constraints.
        pins = re.findall(r"^([A-Za-z0-9][A-Za-z0-9._-]*==\S+)", worker, flags=re.M)
        (work / "worker-pins.txt").write_text("\n".join(pins) + "\n")
        control_in = [d for d in worker_in if requirement_name(d) not in RENDER_ONLY]
        control = compile_lock(args.uv, control_in, work, "control", "-c", "worker-pins.txt")
        WORKER_LOCK.write_text(publish(worker, wheel, "worker", wheel_sha))
        CONTROL_LOCK.write_text(publish(control, wheel, "control", wheel_sha))
    print(f"wrote {WORKER_LOCK.relative_to(ROOT)} and {CONTROL_LOCK.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
