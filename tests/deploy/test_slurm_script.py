"""deploy/slurm/farm-workers.sbatch, run for real with a stand-in ``farm``: a render
worker and its simulation workers per array task, their threads and names, the URL in
their environment only (Apptainer too), SIGTERM handed on, bad settings refused.
"""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from deploy_testing import SBATCH
from farm_testing import run
from stub_farm import Stub, assert_not_in_argv, start, stop

#: Distinctive (found by a substring search), with characters a URL must encode.
SBATCH_PASSWORD = "Sbatch-Pw-3Vm6/t:@x"
SBATCH_URL = "redis://farm-worker:Sbatch-Pw-3Vm6%2Ft%3A%40x@redis.cluster.internal:6379/0"


def sbatch_env(tmp_path: Path, stub: Stub, mode: int = 0o600) -> dict[str, str]:
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    (venv / "bin" / "farm").symlink_to(stub.bin_dir / "farm")
    (venv / "bin" / "python").symlink_to(sys.executable)
    home = tmp_path / "home"
    secret = home / ".config" / "blanketgen-farm" / "redis_worker_password"
    secret.parent.mkdir(parents=True)
    secret.write_text(SBATCH_PASSWORD)
    secret.chmod(mode)
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    return stub.env(
        HOME=str(home),
        FARM_VENV=str(venv),
        FARM_REDIS_HOST="redis.cluster.internal",
        SLURM_JOB_ID="4242",
        SLURM_ARRAY_JOB_ID="4240",
        SLURM_ARRAY_TASK_ID="3",
        SLURM_TMPDIR=str(scratch),
        CUDA_VISIBLE_DEVICES="2",
    )


def by_stage(records: list[dict[str, Any]]) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The render worker's record and the simulation workers' (by name), from argv."""

    def stage(rec: dict[str, Any]) -> str:
        argv = rec["argv"]
        return str(argv[argv.index("--stages") + 1])

    renders = [r for r in records if stage(r) != "simulate"]
    sims = [r for r in records if stage(r) == "simulate"]
    assert len(renders) == 1, [r["argv"] for r in records]
    sims.sort(key=lambda r: r["argv"][r["argv"].index("--name") + 1])
    return renders[0], sims


def run_sbatch(stub: Stub, env: dict[str, str], workers: int) -> tuple[int, str]:
    """Runs the Slurm script until ``workers`` workers run (and no more start), then
    signals it as Slurm does: its exit status and log."""
    proc = start(["bash", str(SBATCH)], env)
    try:
        stub.wait_for_records(workers)
        time.sleep(0.3)
        assert len(stub.records()) == workers, "more workers than asked for"
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=20)
        return rc, proc.stderr.read() if proc.stderr else ""
    finally:
        stop(proc)


def test_sbatch_runs_a_render_and_sim_workers_and_hands_back_on_sigterm(
    tmp_path: Path, stub: Stub
) -> None:
    env = sbatch_env(tmp_path, stub)
    env["SLURM_CPUS_PER_TASK"] = "9"
    proc = start(["bash", str(SBATCH)], env)
    try:
        # One render worker and, by default, two simulation workers.
        render, sims = by_stage(stub.wait_for_records(3))
        time.sleep(0.3)
        assert len(stub.records()) == 3, "more workers than asked for"
        host = socket.gethostname().split(".")[0]
        scratch = tmp_path / "scratch" / "farm-4242-3"
        assert render["argv"] == [
            "worker",
            "--stages",
            "render",
            "--device",
            "optix",
            "--gpu",
            "0",
            "--name",
            f"{host}-slurm4240_3",
            "--work-dir",
            str(scratch / "work"),
        ]
        assert render["env"]["FARM_HEARTBEAT_FILE"] == str(scratch / "farm-heartbeat")
        assert render["env"]["CUDA_VISIBLE_DEVICES"] == "2", "Slurm's GPU choice is kept"
        for i, sim in enumerate(sims, 1):
            # 9 CPUs shared by three workers: 3 threads each.
            assert sim["argv"] == [
                "worker",
                "--stages",
                "simulate",
                "--device",
                "cpu",
                "--threads",
                "3",
                "--name",
                f"{host}-slurm4240_3-sim{i}",
                "--work-dir",
                str(scratch / f"sim{i}" / "work"),
            ]
            assert sim["env"]["FARM_HEARTBEAT_FILE"] == str(scratch / f"sim{i}" / "farm-heartbeat")
            assert sim["env"]["CUDA_VISIBLE_DEVICES"] == "", "a simulation worker sees no GPU"
        for rec in (render, *sims):
            # The URL is in each worker's environment, the password in no argv.
            assert rec["env"]["FARM_REDIS_URL"] == SBATCH_URL
            assert rec["env"]["TMPDIR"] == str(scratch)
        assert_not_in_argv([render, *sims], SBATCH_PASSWORD)
        assert scratch.is_dir()
        # Slurm's --signal=B:TERM@120 (or scancel) signals the batch shell.
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0, proc.stderr.read() if proc.stderr else ""
        terms = {int(p.name.split(".")[-2]) for p in tmp_path.glob("farm-run.*.term")}
        assert terms == set(stub.records_by_pid()), "SIGTERM did not reach every worker"
        assert not scratch.exists(), "the node-local scratch directory was left behind"
    finally:
        stop(proc)


@pytest.mark.parametrize(
    ("settings", "sims", "threads", "stages"),
    [
        ({"FARM_SIM_WORKERS_PER_GPU": "3"}, 3, "0", "render"),
        ({"FARM_SIM_WORKERS_PER_GPU": "1", "SLURM_CPUS_PER_TASK": "8"}, 1, "4", "render"),
        ({"FARM_SIM_THREADS": "5", "SLURM_CPUS_PER_TASK": "8"}, 2, "5", "render"),
        ({"FARM_SIM_WORKERS_PER_GPU": "0", "FARM_WORKER_STAGES": "all"}, 0, None, "all"),
    ],
    ids=["three", "one-of-eight-cpus", "fixed-threads", "single-gpu-all"],
)
def test_sbatch_starts_the_sim_workers_asked_for(
    tmp_path: Path,
    stub: Stub,
    settings: dict[str, str],
    sims: int,
    threads: str | None,
    stages: str,
) -> None:
    env = sbatch_env(tmp_path, stub)
    env.update(settings)
    rc, log = run_sbatch(stub, env, 1 + sims)
    assert rc == 0, log
    render, sim_records = by_stage(stub.records())
    assert render["argv"][1:3] == ["--stages", stages]
    assert len(sim_records) == sims
    for rec in sim_records:
        argv = rec["argv"]
        assert argv[argv.index("--threads") + 1] == threads
        assert "--gpu" not in argv and argv[argv.index("--device") + 1] == "cpu"


def test_sbatch_stops_the_sim_workers_when_the_render_worker_exits(
    tmp_path: Path, stub: Stub
) -> None:
    """A render worker that stops on its own (its GPU failed the device probe) ends the
    task: the simulation workers hand their jobs back rather than hold the GPU node."""
    env = sbatch_env(tmp_path, stub)
    env.update(STUB_EXIT_IF_ARG="render", STUB_EXIT_CODE="2", STUB_EXIT_AFTER="3")
    proc = start(["bash", str(SBATCH)], env)
    try:
        rc = proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        raise AssertionError("the task outlived its render worker") from None
    finally:
        stop(proc)
    assert rc == 2
    render, sims = by_stage(stub.records())
    assert len(sims) == 2
    by_pid = stub.records_by_pid()
    terms = {int(p.name.split(".")[-2]) for p in tmp_path.glob("farm-run.*.term")}
    render_pid = next(pid for pid, rec in by_pid.items() if rec == render)
    assert terms == set(by_pid) - {render_pid}, "the simulation workers were not stopped"
    assert not (tmp_path / "scratch" / "farm-4242-3").exists()


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"FARM_SIM_WORKERS_PER_GPU": "two"}, "FARM_SIM_WORKERS_PER_GPU must be a whole number"),
        ({"FARM_SIM_THREADS": "-1"}, "FARM_SIM_THREADS must be a whole number"),
        ({"FARM_WORKER_STAGES": "simulate"}, "FARM_WORKER_STAGES must be render or all"),
    ],
    ids=["workers", "threads", "stages"],
)
def test_sbatch_refuses_bad_worker_settings(
    tmp_path: Path, stub: Stub, settings: dict[str, str], message: str
) -> None:
    env = sbatch_env(tmp_path, stub)
    env.update(settings)
    result = run(["bash", str(SBATCH)], env=env)
    assert result.returncode == 64
    assert message in result.stderr
    assert not stub.records()


def test_sbatch_hands_apptainer_the_url_in_the_environment(tmp_path: Path, stub: Stub) -> None:
    """With FARM_SIF the workers run in `apptainer exec`: the URL goes in as
    APPTAINERENV_FARM_REDIS_URL (set inside the container even under --cleanenv, and
    over any value the image sets), not as `--env` or `--redis` on its command line.
    Only the render worker gets the GPU (--nv)."""
    apptainer = stub.bin_dir / "apptainer"
    apptainer.symlink_to(stub.bin_dir / "farm")
    sif = tmp_path / "farm-worker.sif"
    sif.write_text("not really an image")
    env = sbatch_env(tmp_path, stub)
    env.update(FARM_SIF=str(sif), FARM_BIND="/project/lab")
    rc, log = run_sbatch(stub, env, 3)
    assert rc == 0, log
    render, sims = by_stage(stub.records())
    assert len(sims) == 2
    scratch = tmp_path / "scratch" / "farm-4242-3"
    assert render["argv"][:2] == ["exec", "--nv"]
    # The worker image sets FARM_HEARTBEAT_FILE itself, which would win over the host's.
    assert render["env"]["APPTAINERENV_FARM_HEARTBEAT_FILE"] == str(scratch / "farm-heartbeat")
    for i, sim in enumerate(sims, 1):
        assert "--nv" not in sim["argv"], "a simulation worker needs no GPU"
        assert sim["env"]["APPTAINERENV_FARM_HEARTBEAT_FILE"] == str(
            scratch / f"sim{i}" / "farm-heartbeat"
        )
    for rec in (render, *sims):
        argv = rec["argv"]
        assert argv[0] == "exec" and str(sif) in argv
        assert argv[argv.index(str(sif)) + 1 :][:2] == ["farm", "worker"]
        assert argv[argv.index("/project/lab") - 1 :][:2] == ["--bind", "/project/lab"]
        assert not any(a.startswith("--env") for a in argv), argv
        assert rec["env"]["APPTAINERENV_FARM_REDIS_URL"] == SBATCH_URL
    assert_not_in_argv([render, *sims], SBATCH_PASSWORD)
    assert SBATCH_PASSWORD not in log


def test_sbatch_runs_a_cpu_render_worker_without_a_gpu(tmp_path: Path, stub: Stub) -> None:
    """FARM_DEVICE=cpu (CPU nodes, `sbatch --gres=none`): the render worker names no
    GPU and sees none, whatever CUDA_VISIBLE_DEVICES the node had."""
    env = sbatch_env(tmp_path, stub)
    env.update(FARM_DEVICE="cpu", FARM_WORKER_STAGES="all", FARM_SIM_WORKERS_PER_GPU="0")
    rc, log = run_sbatch(stub, env, 1)
    assert rc == 0, log
    render, sims = by_stage(stub.records())
    assert not sims
    argv = render["argv"]
    assert argv[argv.index("--device") + 1] == "cpu" and "--gpu" not in argv, argv
    assert argv[argv.index("--stages") + 1] == "all"
    assert render["env"]["CUDA_VISIBLE_DEVICES"] == ""


def test_sbatch_refuses_a_url_with_a_password_from_the_environment(
    tmp_path: Path, stub: Stub
) -> None:
    """A URL with a password in the job's environment came through sbatch, which
    Slurm stores with the job: refused, so that the mistake is not repeated quietly.
    A URL without a password is still taken."""
    env = sbatch_env(tmp_path, stub)
    env["FARM_REDIS_URL"] = SBATCH_URL
    result = run(["bash", str(SBATCH)], env=env)
    assert result.returncode == 64
    assert "env -u FARM_REDIS_URL sbatch" in result.stderr
    assert SBATCH_PASSWORD not in result.stderr
    assert not stub.records()
    env["FARM_REDIS_URL"] = "rediss://redis.cluster.internal:6380/0"
    rc, log = run_sbatch(stub, env, 3)
    assert rc == 0, log
    assert {r["env"]["FARM_REDIS_URL"] for r in stub.records()} == {env["FARM_REDIS_URL"]}


def test_sbatch_refuses_a_password_file_others_can_read(tmp_path: Path, stub: Stub) -> None:
    result = run(["bash", str(SBATCH)], env=sbatch_env(tmp_path, stub, mode=0o644))
    assert result.returncode == 64
    assert "readable by others: chmod 600" in result.stderr
    assert not stub.records()


def test_sbatch_asks_for_one_gpu_per_array_task() -> None:
    directives = dict(
        (m.group(1), m.group(2))
        for m in re.finditer(r"^#SBATCH --([a-z-]+)(?:=(\S+))?", SBATCH.read_text(), re.M)
    )
    assert directives["gres"] == "gpu:1"
    assert re.fullmatch(r"\d+-\d+(%\d+)?", directives["array"])
    assert directives["ntasks"] == "1"
    assert directives["signal"].startswith("B:TERM@")
