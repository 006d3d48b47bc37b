"""Where the deployment files are, and the readers of their formats that the deploy
tests share: Dockerfile instructions, pyproject.toml's pins, the README's deployment
section, code blocks of the docs and their shell lines.

Not collected by pytest (no ``test_`` prefix); the test modules of this folder import
it directly, as they do ``farm_testing``.
"""

from __future__ import annotations

import json
import re
import shlex
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
K8S = ROOT / "deploy" / "k8s"
SLURM = ROOT / "deploy" / "slurm"
ENTRYPOINT = DOCKER / "farm-entrypoint.sh"
HEALTHCHECK = DOCKER / "farm-healthcheck.sh"
SBATCH = SLURM / "farm-workers.sbatch"
INSTALL = SLURM / "install.sh"
SLURM_README = SLURM / "README.md"
DOCKERFILES = [DOCKER / "worker.Dockerfile", DOCKER / "control.Dockerfile"]
SHELL_SCRIPTS = [ENTRYPOINT, HEALTHCHECK, SBATCH, INSTALL]
OUR_IMAGES = ("blanketgen-farm/worker", "blanketgen-farm/control")
#: The heading of the README's deployment section; the section runs to the end.
README_DEPLOY_HEADING = "## Deployment"
#: PyTorch's index of CPU-only wheels: torch comes from it in the locks and the Slurm install.
CPU_TORCH_INDEX = "https://download.pytorch.org/whl/cpu"


def dockerfile_instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) pairs, continuation lines joined, comments dropped."""
    logical: list[str] = []
    buf = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not buf and (not line or line.startswith("#")):
            continue
        if line.startswith("#"):
            continue
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        logical.append(buf + line)
        buf = ""
    out = []
    for line in logical:
        word, _, rest = line.partition(" ")
        out.append((word.upper(), rest.strip()))
    return out


def pyproject_pin(name: str) -> str:
    import tomllib

    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    for dep in deps:
        m = re.fullmatch(rf"{re.escape(name)}\s*==\s*([^\s;,]+)", dep.strip())
        if m:
            return m.group(1)
    raise AssertionError(f"pyproject.toml pins no {name}==VERSION")


def exec_form(args: str) -> list[str]:
    value = json.loads(args)
    assert isinstance(value, list) and all(isinstance(v, str) for v in value), args
    return value


def logical_shell_lines(text: str) -> Iterator[tuple[int, str]]:
    """(first line number, line) with backslash continuations joined, comments dropped."""
    buf, first = "", 0
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if line.startswith("$ "):
            line = line[2:]
        if not buf:
            first = number
            if not line or line.startswith("#"):
                continue
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        yield first, buf + line
        buf = ""
    if buf:
        yield first, buf


def shell_words(line: str) -> list[str]:
    """The words of one shell line, ``&``, ``|`` and ``;`` runs as words of their own and
    a ``#`` comment dropped; ValueError when it does not split (an open quote)."""
    lexer = shlex.shlex(line, posix=True, punctuation_chars="&|;")
    lexer.whitespace_split = True
    lexer.commenters = "#"
    return list(lexer)


def markdown_code(text: str) -> Iterator[tuple[int, str]]:
    """(line offset, code) of fenced and indented code blocks."""
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        if lines[i].lstrip().startswith("```"):
            j = i + 1
            while j < len(lines) and not lines[j].lstrip().startswith("```"):
                j += 1
            yield i + 1, "\n".join(lines[i + 1 : j])
            i = j + 1
            continue
        if lines[i].startswith("    ") and (i == 0 or not lines[i - 1].strip()):
            j = i
            while j < len(lines) and (lines[j].startswith("    ") or not lines[j].strip()):
                j += 1
            yield i, "\n".join(line[4:] for line in lines[i:j])
            i = j
            continue
        i += 1


def readme_deployment_section() -> tuple[str, int]:
    text = (ROOT / "README.md").read_text()
    at = text.find(f"\n{README_DEPLOY_HEADING}\n")
    assert at >= 0, f"README.md has no '{README_DEPLOY_HEADING}' section"
    return text[at + 1 :], text[: at + 1].count("\n")
