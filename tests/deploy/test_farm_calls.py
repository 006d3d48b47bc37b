"""Every ``farm ...`` command line that an image, the compose file, a manifest, the
Slurm script or the deployment docs run (:mod:`farm_calls`) is parsed against the Typer
app: subcommand, every flag, flag values, positional arguments. A renamed flag in the
CLI breaks this test rather than a deployment.
"""

from __future__ import annotations

import re
from typing import Any

import yaml
from deploy_testing import DOCKER, SBATCH, SLURM_README, readme_deployment_section
from farm_calls import all_farm_calls
from farm_testing import COMPOSE


def farm_click_command() -> Any:
    import typer.main

    from farm.cli import app

    return typer.main.get_command(app)


def _context(cmd: Any) -> Any:
    """A parsing context of the click flavour ``cmd`` belongs to (typer may vendor click)."""
    return cmd.context_class(cmd)


def _is_group(cmd: Any) -> bool:
    return callable(getattr(cmd, "list_commands", None)) and callable(
        getattr(cmd, "get_command", None)
    )


def check_call(root: Any, argv: tuple[str, ...]) -> list[str]:
    """Problems of ``farm argv`` against the click command tree (empty: it parses).

    Duck-typed on click's Command/Group/Option/Argument attributes, because typer
    ships its own copy of click in some versions.
    """
    cmd, path, i = root, ["farm"], 0
    while _is_group(cmd):
        if i >= len(argv):
            return [f"'{' '.join(path)}' needs a subcommand"]
        token = argv[i]
        if token in ("--help", "-h"):
            return []
        sub = cmd.get_command(_context(cmd), token)
        if sub is None:
            known = ", ".join(sorted(cmd.list_commands(_context(cmd))))
            return [f"'{' '.join(path)}' has no subcommand {token!r} (it has: {known})"]
        cmd, i = sub, i + 1
        path.append(token)
    name = " ".join(path)
    options: dict[str, Any] = {}
    arguments: list[Any] = []
    for param in cmd.params:
        if param.param_type_name == "option":
            for opt in (*param.opts, *param.secondary_opts):
                options[opt] = param
        elif param.param_type_name == "argument":
            arguments.append(param)
    problems: list[str] = []
    positionals: list[str] = []
    seen: set[str] = set()
    rest = list(argv[i:])
    while rest:
        token = rest.pop(0)
        if token == "--":
            positionals += rest
            break
        if token == "--help":
            return problems
        if token.startswith("-") and token != "-" and not re.fullmatch(r"-\d+(\.\d+)?", token):
            flag, eq, _ = token.partition("=")
            option = options.get(flag)
            if option is None:
                known = ", ".join(sorted(o for o in options if o.startswith("--")))
                problems.append(f"'{name}' has no option {flag} (it has: {known})")
                continue
            seen.add(option.name)
            takes_value = not option.is_flag and not option.count
            if takes_value and not eq:
                if not rest or rest[0].startswith("--"):
                    problems.append(f"'{name}': {flag} needs a value")
                else:
                    del rest[: max(option.nargs, 1)]
            elif not takes_value and eq:
                problems.append(f"'{name}': {flag} is a flag and takes no value")
            continue
        positionals.append(token)
    if not any(a.nargs == -1 for a in arguments):
        capacity = sum(a.nargs for a in arguments)
        if len(positionals) > capacity:
            problems.append(
                f"'{name}' takes {capacity} positional argument(s), got {len(positionals)}:"
                f" {positionals}"
            )
    required = sum(a.nargs for a in arguments if a.required and a.nargs > 0)
    if len(positionals) < required:
        problems.append(f"'{name}' needs {required} positional argument(s), got {len(positionals)}")
    for param in options.values():
        if param.required and param.name not in seen and not param.envvar:
            problems.append(f"'{name}' needs {param.opts[0]}")
    return sorted(set(problems))


def test_farm_calls_are_found() -> None:
    """The extraction itself: the calls the deployment depends on are all seen."""
    calls = all_farm_calls()
    where = {(c.source.split(":")[0].split(" ")[0], c.argv[0]) for c in calls}
    for expected in [
        ("docker/farm-entrypoint.sh", "worker"),
        ("docker/farm-entrypoint.sh", "dashboard"),
        ("deploy/slurm/farm-workers.sbatch", "worker"),
        ("docker/compose.yaml", "worker"),
        ("docker/compose.yaml", "dashboard"),
        ("deploy/k8s/workers.yaml", "worker"),
        ("deploy/k8s/sim-workers.yaml", "worker"),
        ("deploy/k8s/dashboard.yaml", "dashboard"),
        ("docker/worker.Dockerfile", "worker"),
        ("docker/control.Dockerfile", "dashboard"),
        ("README.md", "submit"),
        ("deploy/slurm/README.md", "submit"),
    ]:
        assert expected in where, (
            f"no `farm {expected[1]}` found in {expected[0]}; found {sorted(where)}"
        )
    worker = next(c for c in calls if c.source.startswith("deploy/k8s/workers.yaml"))
    assert worker.argv[0] == "worker", worker


def test_the_checker_catches_a_renamed_flag() -> None:
    import typer
    import typer.main

    demo = typer.Typer()

    @demo.command()
    def worker(redis: str = typer.Option(..., "--redis"), gpu: int = 0) -> None:
        """A worker."""

    @demo.command()
    def submit(root: str, smpl: str = typer.Option(...), dry_run: bool = False) -> None:
        """A submit."""

    root = typer.main.get_command(demo)
    assert check_call(root, ("worker", "--redis", "redis://x", "--gpu", "1")) == []
    assert check_call(root, ("submit", "/data", "--smpl", "/s", "--dry-run")) == []
    assert check_call(root, ("worker", "--redsi", "redis://x")) != []
    assert check_call(root, ("worker", "--gpu", "1")) != []  # --redis is required
    assert check_call(root, ("worker", "--redis")) != []  # no value
    assert check_call(root, ("submit", "--smpl", "/s")) != []  # DATASET missing
    assert check_call(root, ("submit", "/a", "/b", "--smpl", "/s")) != []  # one too many
    assert check_call(root, ("render", "--redis", "x")) != []


def test_every_farm_call_in_the_deployment_exists_in_the_cli() -> None:
    root = farm_click_command()
    problems = []
    for call in all_farm_calls():
        for problem in check_call(root, call.argv):
            problems.append(f"{call}\n    -> {problem}")
    assert not problems, "deployment files run farm commands the CLI does not have:\n" + "\n".join(
        problems
    )


def test_readme_names_ports_volumes_and_secrets() -> None:
    section, _ = readme_deployment_section()
    compose_doc = yaml.safe_load(COMPOSE.read_text())
    for secret in compose_doc["secrets"]:
        assert secret in section, f"the README's deployment section does not name secret {secret}"
    for volume in compose_doc["volumes"]:
        assert volume in section, f"the README's deployment section does not name volume {volume}"
    for port in ("8080", "6379"):
        assert port in section
    for variable in ("FARM_DATASET_DIR", "FARM_SMPL_DIR", "FARM_OUTPUT_DIR", "--scale worker="):
        assert variable in section
    for k8s_secret in ("farm-redis", "farm-dashboard", "farm-s3"):
        assert k8s_secret in section


def test_worker_kind_settings_are_documented() -> None:
    """The settings of the two kinds of worker, where an operator looks for them:
    env.example (with the compose file's own defaults), the README's deployment
    section, the Slurm script's header and its how-to."""
    compose_text = COMPOSE.read_text()
    example = (DOCKER / "env.example").read_text()
    section, _ = readme_deployment_section()
    for var, default in (
        ("FARM_WORKER_STAGES", "render"),
        ("FARM_SIM_WORKERS", "2"),
        ("FARM_SIM_THREADS", "4"),
        ("FARM_SIM_CPUS", "4"),
    ):
        m = re.search(rf"\$\{{{var}:-([^}}]*)\}}", compose_text)
        assert m, f"compose.yaml does not read {var}"
        assert m.group(1) == default, f"compose.yaml: {var} defaults to {m.group(1)!r}"
        documented = re.search(rf"^#?{var}=(\S*)$", example, re.M)
        assert documented, f"docker/env.example does not document {var}"
        if default:
            assert documented.group(1) == default, f"env.example: {var}={documented.group(1)}"
        assert var in section, f"README.md (Deployment) does not name {var}"
    header = SBATCH.read_text().split("#SBATCH", 1)[0]
    slurm_readme = SLURM_README.read_text()
    for var in ("FARM_SIM_WORKERS_PER_GPU", "FARM_SIM_THREADS", "FARM_WORKER_STAGES"):
        assert f"#   {var}" in header, f"farm-workers.sbatch's header does not document {var}"
        assert var in slurm_readme and var in section, var
    # The deployments run simulation workers beside the render workers: the documented
    # submits split the stages, so that the CPUs simulate while the GPUs render.
    submits = [c for c in all_farm_calls() if c.argv[:1] == ("submit",)]
    assert submits
    for call in submits:
        assert "--split-stages" in call.argv, str(call)
