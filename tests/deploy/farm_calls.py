"""Every ``farm ...`` command line the deployment runs: the entry point and the images'
CMDs, the compose services, the Kubernetes containers, the Slurm script and the
deployment docs. test_farm_calls checks each against the CLI; test_command_line_secrets
keeps the Redis URL off them.
"""

from __future__ import annotations

import os
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

import yaml
from deploy_testing import (
    DOCKERFILES,
    ENTRYPOINT,
    OUR_IMAGES,
    ROOT,
    SBATCH,
    SLURM,
    dockerfile_instructions,
    exec_form,
    logical_shell_lines,
    markdown_code,
    readme_deployment_section,
    shell_words,
)
from farm_testing import COMPOSE
from k8s_testing import k8s_documents, k8s_name


@dataclass(frozen=True)
class FarmCall:
    """One invocation of the farm CLI found in a deployment file."""

    source: str
    argv: tuple[str, ...]

    def __str__(self) -> str:
        return f"{self.source}: farm {shlex.join(self.argv)}"


SHELL_STOP = {"&", "&&", "||", "|", ";", ")", "2>&1", ">&2"}


def farm_argv_in(tokens: list[str]) -> list[str] | None:
    """The arguments after the `farm` executable (or after the compose `cli` service)."""
    start = None
    for i, tok in enumerate(tokens):
        if i and re.fullmatch(r"-[a-zA-Z]", tokens[i - 1]):
            continue  # `[ -x .../farm ]`: a test of the file, not a call
        if os.path.basename(tok) == "farm":
            start = i + 1
            break
        if tok == "cli" and "compose" in tokens[:i] and "run" in tokens[:i]:
            start = i + 1
            break
    if start is None:
        return None
    return cut_at_shell_operator(tokens[start:])


def cut_at_shell_operator(tokens: list[str]) -> list[str]:
    argv = []
    for tok in tokens:
        if tok in SHELL_STOP or tok.startswith((">", "2>", "<")):
            break
        argv.append(tok)
    return argv


def shell_calls(path: Path, text: str | None = None, offset: int = 0) -> list[FarmCall]:
    text = path.read_text() if text is None else text
    calls = []
    for number, line in logical_shell_lines(text):
        if (
            not re.search(r"(^|[\s/\"'])farm[\"']?\s", line)
            and " cli " not in f" {line} "
            and ENTRYPOINT.name not in line
        ):
            continue
        try:
            tokens = shell_words(line)
        except ValueError as e:
            raise AssertionError(f"{path}:{number + offset}: cannot split {line!r}: {e}") from None
        where = f"{path.relative_to(ROOT)}:{number + offset}"
        entry = [i for i, t in enumerate(tokens) if os.path.basename(t) == ENTRYPOINT.name]
        if entry and path != ENTRYPOINT:
            # `kubectl exec ... -- farm-entrypoint.sh status`: what the entry point runs.
            call = image_args(where, cut_at_shell_operator(tokens[entry[0] + 1 :]))
            if call:
                calls.append(call)
            continue
        argv = farm_argv_in(tokens)
        if argv is None:
            continue
        calls.append(FarmCall(where, tuple(argv)))
    return calls


def entrypoint_modes() -> dict[str, FarmCall]:
    """The `case` arm of farm-entrypoint.sh each `exec farm ...` line belongs to."""
    modes: dict[str, FarmCall] = {}
    label = None
    lines = ENTRYPOINT.read_text().splitlines()
    calls = {int(c.source.rsplit(":", 1)[1]): c for c in shell_calls(ENTRYPOINT)}
    for number, raw in enumerate(lines, 1):
        m = re.fullmatch(r"\s*([a-z]+)\)\s*", raw)
        if m:
            label = m.group(1)
        if number in calls and label:
            modes.setdefault(label, calls[number])
    return modes


def image_args(source: str, args: list[str]) -> FarmCall | None:
    """What the image's entry point makes of ``args``; None for a mode checked elsewhere."""
    modes = entrypoint_modes()
    if args and args[0] in modes:
        extra = tuple(args[1:])
        base = tuple(a for a in modes[args[0]].argv if a != "$@")
        return FarmCall(f"{source} (via farm-entrypoint.sh {args[0]})", base + extra)
    return FarmCall(source, tuple(args)) if args else None


def all_farm_calls() -> list[FarmCall]:
    calls: list[FarmCall] = []
    # Shell scripts the images and Slurm run.
    calls += shell_calls(ENTRYPOINT)
    calls += shell_calls(SBATCH)
    # Dockerfile CMDs through the entry point.
    for dockerfile in DOCKERFILES:
        for word, rest in dockerfile_instructions(dockerfile):
            if word == "CMD":
                call = image_args(f"docker/{dockerfile.name} CMD", exec_form(rest))
                if call:
                    calls.append(call)
    # Compose services' commands (the raw file: no environment needed to read them).
    compose_doc = yaml.safe_load(COMPOSE.read_text())
    for name, service in compose_doc["services"].items():
        image = str(service.get("image", ""))
        if any(image.startswith(i) for i in OUR_IMAGES) or "build" in service:
            command = service.get("command")
            if isinstance(command, str):
                command = shlex.split(command)
            if command:
                call = image_args(f"docker/compose.yaml services.{name}.command", command)
                if call:
                    calls.append(call)
    # Kubernetes containers running our images.
    for path, doc in k8s_documents():
        spec = doc.get("spec", {})
        pod = spec.get("template", {}).get("spec") or spec.get("jobTemplate", {}).get(
            "spec", {}
        ).get("template", {}).get("spec")
        for container in (pod or {}).get("containers", []):
            if not container["image"].startswith(OUR_IMAGES):
                continue
            where = f"{path.relative_to(ROOT)} {doc['kind']}/{k8s_name(doc)}"
            command = container.get("command")
            args = [str(a) for a in container.get("args", [])]
            if command:
                argv = farm_argv_in([str(c) for c in command] + args)
                assert argv is not None, f"{where}: a command that does not run farm: {command}"
                calls.append(FarmCall(where, tuple(argv)))
            else:
                call = image_args(where, args)
                if call:
                    calls.append(call)
    # The operator docs.
    section, offset = readme_deployment_section()
    for line_offset, code in markdown_code(section):
        calls += shell_calls(ROOT / "README.md", code, offset + line_offset)
    slurm_readme = SLURM / "README.md"
    for line_offset, code in markdown_code(slurm_readme.read_text()):
        calls += shell_calls(slurm_readme, code, line_offset)
    # "$@" passes the caller's own arguments on; `farm "$@"` is a pass-through.
    calls = [FarmCall(c.source, tuple(a for a in c.argv if a != "$@")) for c in calls]
    return [c for c in calls if c.argv and not c.argv[0].startswith("$")]
