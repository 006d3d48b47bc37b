"""The compose stack, run: docker/compose.yaml as Docker Compose resolves it, each
service started as a plain process through the image's entry point, without an engine.

Why not a mock: tests/deploy/ reads the compose model and runs the entry point
with a stand-in ``farm``; neither shows that the services, wired as the compose file
wires them (environment after interpolation, secret files, mounts, ports, the Redis
start command), make a farm that renders. Here they do, with the real redis-server,
the real ``farm`` and Blender:

- ``.env`` and the secret files are made as docker/env.example and the README's
  compose section tell an operator to (this box has no GPU: ``FARM_DEVICE=cpu`` and
  docker/compose.cpu.yaml in ``COMPOSE_FILE``, so that no service reserves a GPU);
- ``docker-compose config`` resolves the model; each service runs with exactly its
  ``environment:`` (over its image's ``ENV``), its command, its secrets under
  /run/secrets, its volumes and configs at their container paths and the image's
  user (uid 1000, or root for Redis). Every service has a mount namespace, a root
  and a host name of its own (the host's system folders read-only, a private /tmp,
  /run and /home), so the processes see the paths the containers see; all share one
  network namespace with loopback only, where ``redis`` resolves to 127.0.0.1 as
  compose's DNS would have it, and the ``ports:`` are published to the host's
  loopback by a small forwarder, as Docker's proxy does;
- a tiny split run of the sample is submitted with the README's ``cli submit``;
- the render worker gets SIGTERM mid-render (a Blender process of its job alive),
  as from ``docker compose stop``; it hands the job back and exits 0 (which
  ``restart: on-failure`` leaves stopped), and a new one is started, as ``docker
  compose up`` would; then Redis is killed mid-render and started again on its
  append-only file (its volume), as ``restart: unless-stopped`` would;
- at the end every job succeeded in the ledger, every video is whole (all frames of
  its manifest present, checksums matching), the dashboard answered on its published
  port, and the dashboard token (a secret file) appears in no service's output.

What differs from a container, on purpose: no image is built (the host's Python,
Blender wheel and redis-server, Debian's 7.0 rather than the image's 7.4, run, and
PYTHONPATH points at this checkout, the project the image would install); tini is
not PID 1 (no PID namespace: the entry point execs ``farm``, so signals reach it as
they would through tini); the official
Redis image's docker-entrypoint.sh is a stand-in that does what it does for
``redis-server`` (chown the data folder, drop to the redis user); CPU and memory
limits, health-check timing and restart policies are not applied.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import secrets
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
ENTRYPOINT = DOCKER / "farm-entrypoint.sh"
README = ROOT / "README.md"

#: Host folders that every service's root shows read-only, as an image's own system
#: files (/work holds this checkout and the venv; /dev, /proc and /sys stay writable).
HOST_DIRS = ("bin", "sbin", "lib", "lib32", "lib64", "libx32", "usr", "etc", "opt", "var", "work")
KERNEL_DIRS = ("dev", "proc", "sys")
#: Private, empty per service, as in a fresh container.
PRIVATE_DIRS = ("tmp", "run", "home", "root")
CLONE_NEWNET = 0x40000000
#: The compose file's Redis ACL users, one password secret each (redis_<role>_password).
REDIS_ROLES = ("admin", "worker", "operator", "submit")
SYSTEM_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"

#: The official Redis image's docker-entrypoint.sh, for `redis-server`: own the data
#: folder, then run as the redis user (gosu there, setpriv here).
REDIS_IMAGE_ENTRYPOINT = """#!/bin/sh
set -e
if [ "$1" = redis-server ] && [ "$(id -u)" = 0 ]; then
    find . \\! -user redis -exec chown redis '{}' +
    exec setpriv --reuid=redis --regid=redis --init-groups "$@"
fi
exec "$@"
"""


# --------------------------------------------------------------------------------------
# Inside the namespaces: the launcher (a service's "container") and the port forwarder.
# They run as `python this_file launch|forward ...`, so they import nothing of pytest's.
# --------------------------------------------------------------------------------------


def _sh(*cmd: str) -> None:
    subprocess.run(cmd, check=True)


def _inside(root: str, path: str) -> str:
    """``path`` of the container as a host path under ``root``, symlinks followed
    inside the root (a host /var/lock -> /run/lock must land in the private /run)."""
    parts = [p for p in path.split("/") if p]
    cur = root
    for i, part in enumerate(parts):
        nxt = os.path.join(cur, part)
        if os.path.islink(nxt):
            link = os.readlink(nxt)
            rest = "/".join(parts[i + 1 :])
            base = link if link.startswith("/") else os.path.join(cur[len(root) :] or "/", link)
            return _inside(root, os.path.normpath(os.path.join(base, rest)))
        cur = nxt
    return cur


def _mountpoint(root: str, target: str, is_dir: bool) -> str:
    """Make ``target`` exist as a mount point; under a read-only host folder, cover its
    nearest existing parent with a tmpfs first (as an image would have the folder)."""
    host = _inside(root, target)
    try:
        if os.path.lexists(host):
            pass
        elif is_dir:
            os.makedirs(host)
        else:
            os.makedirs(os.path.dirname(host), exist_ok=True)
            open(host, "a").close()  # noqa: SIM115 - an empty file to mount over
    except OSError:
        parent = os.path.dirname(host)
        while not os.path.isdir(parent):
            parent = os.path.dirname(parent)
        _sh("mount", "-t", "tmpfs", "-o", "mode=755", "tmpfs", parent)
        return _mountpoint(root, target, is_dir)
    return host


def _launch(spec_file: str) -> None:
    """Build the service's root in this (new, private) mount namespace and exec it."""
    spec = json.loads(Path(spec_file).read_text())
    root = spec["root"]
    _sh("mount", "-t", "tmpfs", "-o", "mode=755", "tmpfs", root)
    for name in HOST_DIRS + KERNEL_DIRS:
        host = "/" + name
        if os.path.islink(host):
            os.symlink(os.readlink(host), os.path.join(root, name))
        elif os.path.isdir(host):
            os.mkdir(os.path.join(root, name))
            _sh("mount", "--rbind", host, os.path.join(root, name))
            if name in HOST_DIRS:
                _sh("mount", "-o", "remount,bind,ro", os.path.join(root, name))
    for name in PRIVATE_DIRS:
        os.mkdir(os.path.join(root, name))
        mode = "1777" if name == "tmp" else "755"
        _sh("mount", "-t", "tmpfs", "-o", f"mode={mode}", "tmpfs", os.path.join(root, name))
    uid, gid = spec["uid"], spec["gid"]
    for m in spec["mounts"]:
        point = _mountpoint(root, m["target"], os.path.isdir(m["source"]))
        _sh("mount", "--rbind", m["source"], point)
        if m.get("read_only"):
            _sh("mount", "-o", "remount,bind,ro", point)
    workdir = _mountpoint(root, spec["workdir"], True)
    if uid:
        os.chown(workdir, uid, gid)
    socket.sethostname(spec["hostname"])  # its own UTS namespace, as a container's
    os.chroot(root)
    os.chdir(spec["workdir"])
    if uid:
        os.setgroups([])
        os.setgid(gid)
        os.setuid(uid)
    argv = spec["argv"]
    os.execvpe(argv[0], argv, spec["env"])


def _pipe(a: socket.socket, b: socket.socket) -> None:
    try:
        while data := a.recv(65536):
            b.sendall(data)
    except OSError:
        pass
    finally:
        for s in (a, b):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)


def _accept(listener: socket.socket, port: int) -> None:
    while True:
        conn, _ = listener.accept()
        try:
            up = socket.create_connection(("127.0.0.1", port), timeout=5)
            up.settimeout(None)
        except OSError:
            conn.close()
            continue
        for a, b in ((conn, up), (up, conn)):
            threading.Thread(target=_pipe, args=(a, b), daemon=True).start()


def _forward(netns: str, *ports: str) -> None:
    """Docker's port publishing: listen on HOST_IP:HOST_PORT here, connect to PORT in
    the stack's network namespace (entered after listening, before any thread)."""
    listeners = []
    for spec in ports:
        host_ip, host_port, port = spec.split(":")
        listeners.append((socket.create_server((host_ip, int(host_port))), int(port)))
    libc = ctypes.CDLL(None, use_errno=True)
    with open(netns) as fh:
        if libc.setns(fh.fileno(), CLONE_NEWNET) != 0:
            raise OSError(ctypes.get_errno(), "setns")
    for listener, port in listeners:
        threading.Thread(target=_accept, args=(listener, port), daemon=True).start()
    print("forwarding", flush=True)
    threading.Event().wait()


if __name__ == "__main__":
    {"launch": _launch, "forward": _forward}[sys.argv[1]](*sys.argv[2:])
    sys.exit(0)


# --------------------------------------------------------------------------------------
# The test side.
# --------------------------------------------------------------------------------------

import pytest  # noqa: E402
from farm_testing import (  # noqa: E402
    FAST,
    blender_processes,
    howto_line,
    verify_checksums,
    wait_for,
)

from farm.broker.connection import parse_redis_url  # noqa: E402
from farm.scheduler.ledger import JobRecord, JobState, Ledger  # noqa: E402
from farm.scheduler.plan import is_simulation  # noqa: E402
from farm.storage.layout import STAGING, read_manifest  # noqa: E402

pytestmark = [pytest.mark.cluster, pytest.mark.slow, pytest.mark.redis, pytest.mark.blender]

RUN = "3dpw-full"  # the README's run name
#: The README's submit, for a tiny split run: one sequence, six frames, tiny cloth.
TINY = [
    "--sequence", "outdoors_solo_00", "--profile", "fast", "--grid", "6", "--settle", "1",
    "--settle-max", "1", "--samples", "2", "--scale", "0.25", "--frames", "6",
]  # fmt: skip
FARM_UID = 1000  # the images' USER 1000:1000


def image_config(dockerfile: Path) -> tuple[dict[str, str], str, str]:
    """An image's ENV (PATH with the venv this test runs in), WORKDIR and USER."""
    env: dict[str, str] = {}
    workdir, user = "/", "0:0"
    text = dockerfile.read_text().replace("\\\n", " ")
    for line in text.splitlines():
        word, _, rest = line.strip().partition(" ")
        if word == "ENV":
            for item in shlex.split(rest):
                key, _, value = item.partition("=")
                env[key] = value
        elif word == "WORKDIR":
            workdir = rest.strip()
        elif word == "USER":
            user = rest.strip()
    env["PATH"] = f"{Path(sys.executable).parent}:{SYSTEM_PATH}"
    env["VIRTUAL_ENV"] = sys.prefix
    return env, workdir, user


@dataclass
class Stack:
    """The running services (plain processes) and where their files are."""

    tmp: Path
    model: dict[str, Any]
    netns: str
    passwords: dict[str, str]  # Redis's ACL users' passwords, by role
    token: str
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    starts: int = 0

    @property
    def out(self) -> Path:
        return self.tmp / "out"

    def log(self, name: str) -> Path:
        return self.tmp / "logs" / f"{name}.log"

    def start(self, service: str, name: str, command: list[str] | None = None) -> None:
        """``docker compose up``/``run`` of one service: its root, mounts, secrets,
        environment, user and command, in the stack's network namespace."""
        svc = self.model["services"][service]
        self.starts += 1
        mounts: list[dict[str, Any]] = []
        for secret in svc.get("secrets", []):
            target = secret.get("target") or f"/run/secrets/{secret['source']}"
            if not target.startswith("/"):
                target = f"/run/secrets/{target}"
            source = self.model["secrets"][secret["source"]]["file"]
            mounts.append({"source": source, "target": target, "read_only": True})
        for config in svc.get("configs", []):
            source = self.model["configs"][config["source"]]["file"]
            mounts.append({"source": source, "target": config["target"], "read_only": True})
        for vol in svc.get("volumes", []):
            source = vol["source"]
            if vol["type"] == "volume":
                source = str(self.tmp / "volumes" / source)
                Path(source).mkdir(parents=True, exist_ok=True)
            elif vol.get("bind", {}).get("create_host_path"):
                Path(source).mkdir(parents=True, exist_ok=True)
            mounts.append(
                {"source": source, "target": vol["target"], "read_only": vol.get("read_only")}
            )
        # compose's network: every service name resolves, here all on one loopback,
        # and so does the container's own host name.
        hostname = f"{name}-{self.starts}"
        hosts = self.tmp / "roots" / f"{hostname}.hosts"
        hosts.write_text(f"127.0.0.1 localhost {hostname} {' '.join(self.model['services'])}\n")
        mounts.append({"source": str(hosts), "target": "/etc/hosts"})
        # The interpreter's prefix lives under /root, private in each root; the checkout
        # (code and venv) too where it lies outside the host folders shown (a CI clone
        # under /tmp).
        mounts.append({"source": sys.base_prefix, "target": sys.base_prefix, "read_only": True})
        for path in sorted({ROOT, Path(sys.prefix)}):
            if path.parts[1] not in HOST_DIRS:
                mounts.append({"source": str(path), "target": str(path), "read_only": True})
        if "build" in svc:
            build = svc["build"]
            env, workdir, user = image_config(Path(build["context"]) / build["dockerfile"])
            argv = [str(ENTRYPOINT), *(command or svc["command"])]
            env.update(PYTHONPATH=str(ROOT), HOME="/home/farm")
        else:  # the official Redis image
            env = {"PATH": SYSTEM_PATH}
            workdir, user = "/data", "0:0"
            argv = [*svc["entrypoint"], *(svc.get("command") or [])]
            stand_in = self.tmp / "docker-entrypoint.sh"
            stand_in.write_text(REDIS_IMAGE_ENTRYPOINT)
            stand_in.chmod(0o755)
            mounts.append(
                {"source": str(stand_in), "target": "/usr/local/bin/docker-entrypoint.sh"}
            )
        env.update({k: str(v) for k, v in (svc.get("environment") or {}).items() if v is not None})
        uid, _, gid = user.partition(":")
        root = self.tmp / "roots" / hostname
        root.mkdir(parents=True)
        spec = {
            "root": str(root),
            "mounts": mounts,
            "env": env,
            "argv": argv,
            "uid": int(uid),
            "gid": int(gid or uid),
            "workdir": workdir,
            "hostname": hostname,
        }
        spec_file = self.tmp / "roots" / f"{hostname}.json"
        spec_file.write_text(json.dumps(spec))
        # The stack's network namespace, then a mount and UTS namespace of its own.
        namespaces = ["nsenter", f"--net={self.netns}", "unshare", "--mount", "--uts"]
        launch = [sys.executable, __file__, "launch", str(spec_file)]
        with self.log(name).open("ab") as log:
            self.procs[name] = subprocess.Popen(
                [*namespaces, "--propagation", "private", *launch],
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )

    def healthy(self, service: str, name: str) -> bool:
        """The service's compose health check, run inside it as ``docker exec`` would."""
        test = self.model["services"][service]["healthcheck"]["test"]
        assert test[0] == "CMD-SHELL", test
        pid = self.procs[name].pid
        result = subprocess.run(
            ["nsenter", "-t", str(pid), "-m", "-n", "-r", "-w", "/bin/sh", "-c", test[1]],
            capture_output=True,
            timeout=30,
        )
        return result.returncode == 0

    def alive(self, name: str) -> subprocess.Popen[bytes]:
        proc = self.procs[name]
        assert proc.poll() is None, f"{name} exited ({proc.returncode}):\n{self.tail(name)}"
        return proc

    def tail(self, name: str) -> str:
        return self.log(name).read_text(errors="replace")[-4000:]

    def stop(self, name: str, sig: signal.Signals = signal.SIGTERM, timeout: float = 90) -> int:
        proc = self.procs[name]
        if proc.poll() is None:
            proc.send_signal(sig)
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        return proc.returncode


def make_operator_files(tmp: Path, sample: Any) -> dict[str, str]:
    """What the README's compose steps 3 and 4 make: secrets (uid 1000, mode 600), the
    host folders and docker/.env from env.example with the three paths set."""
    secrets_dir = tmp / "secrets"
    secrets_dir.mkdir()
    values = {
        **{f"redis_{role}_password": secrets.token_hex(32) for role in REDIS_ROLES},
        "dashboard_token": secrets.token_hex(24),
        "aws_credentials": "",
    }
    for name, value in values.items():
        path = secrets_dir / name
        path.write_text(f"{value}\n" if value else "")
        os.chown(path, FARM_UID, FARM_UID)
        path.chmod(0o600)
    # The dataset as an operator has it, readable by all (pytest's own folders are
    # 0700): hard links, no copy of the images.
    dataset = tmp / "3dpw"
    shutil.copytree(sample.dataset_root, dataset, copy_function=os.link)
    # Step 4 makes the output and export folders, owned by uid 1000.
    for folder in (tmp / "out", tmp / "export"):
        folder.mkdir()
        os.chown(folder, FARM_UID, FARM_UID)
    settings = {
        "FARM_DATASET_DIR": str(dataset),
        "FARM_SMPL_DIR": str(sample.smpl_dir),
        "FARM_OUTPUT_DIR": str(tmp / "out"),
        "FARM_EXPORT_DIR": str(tmp / "export"),
        "FARM_SECRETS_DIR": str(secrets_dir),
        # No GPU on this box: README, "FARM_DEVICE=cpu" and compose.cpu.yaml.
        "FARM_DEVICE": "cpu",
        "COMPOSE_FILE": "compose.yaml:compose.cpu.yaml",
        "FARM_SIM_WORKERS": "1",
        "FARM_SIM_THREADS": "1",
        "FARM_SIM_CPUS": "1",
        "FARM_REDIS_HOST_PORT": str(free_port()),
        "FARM_DASHBOARD_HOST_PORT": str(free_port()),
    }
    lines = []
    for line in (DOCKER / "env.example").read_text().splitlines():
        key = line.lstrip("#").partition("=")[0]
        if key in settings and "=" in line and " " not in key:
            line = f"{key}={settings.pop(key)}"
        lines.append(line)
    assert not settings, f"env.example lacks {sorted(settings)}"
    (tmp / ".env").write_text("\n".join(lines) + "\n")
    return values


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def compose_model(tmp: Path) -> dict[str, Any]:
    """``docker-compose config`` in docker/ (the README's ``cd docker``) with the
    operator's env file, which also names the compose files (COMPOSE_FILE)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("FARM_", "COMPOSE_"))}
    env["DOCKER_CONFIG"] = str(tmp / "docker-config")
    tool = Path(sys.executable).parent / "docker-compose"
    cmd = [str(tool), "--env-file", str(tmp / ".env"), "--profile", "cli", "config"]
    result = subprocess.run(
        [*cmd, "--format", "json"], capture_output=True, text=True, env=env, cwd=DOCKER, timeout=120
    )
    assert result.returncode == 0, result.stderr
    return unescape(json.loads(result.stdout))


def unescape(value: Any) -> Any:
    """``config`` prints a literal ``$`` as ``$$`` (its output is a compose file
    again); the engine hands the container a single ``$``."""
    if isinstance(value, str):
        return value.replace("$$", "$")
    if isinstance(value, list):
        return [unescape(v) for v in value]
    if isinstance(value, dict):
        return {k: unescape(v) for k, v in value.items()}
    return value


def published(model: dict[str, Any], service: str) -> list[str]:
    return [
        f"{p.get('host_ip') or '0.0.0.0'}:{p['published']}:{p['target']}"
        for p in model["services"][service].get("ports", [])
    ]


@pytest.fixture(scope="module")
def stack(sample60: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    if os.geteuid() != 0:
        # As the Slurm test without Slurm: mounts, namespaces and uid 1000 need root.
        pytest.skip("the compose stack runs as root only (mount and network namespaces)")
    tmp = tmp_path_factory.mktemp("compose")
    (tmp / "logs").mkdir()
    (tmp / "roots").mkdir()
    values = make_operator_files(tmp, sample60)
    model = compose_model(tmp)
    # Docker refuses to start a service that reserves a device this box lacks.
    for name, svc in model["services"].items():
        reserved = svc.get("deploy", {}).get("resources", {}).get("reservations", {})
        assert not reserved.get("devices"), f"{name} reserves {reserved['devices']}: no GPU here"
    # compose's network: every service name resolves, here all on one loopback.
    holder = subprocess.Popen(
        ["unshare", "--net", "sh", "-c", "ip link set lo up && echo up && exec sleep infinity"],
        stdout=subprocess.PIPE,
    )
    assert holder.stdout is not None and holder.stdout.readline() == b"up\n"
    netns = f"/proc/{holder.pid}/ns/net"
    ports = published(model, "redis") + published(model, "dashboard")
    forwarder = subprocess.Popen(
        [sys.executable, __file__, "forward", netns, *ports], stdout=subprocess.PIPE
    )
    assert forwarder.stdout is not None and forwarder.stdout.readline() == b"forwarding\n"
    passwords = {role: values[f"redis_{role}_password"] for role in REDIS_ROLES}
    s = Stack(tmp, model, netns, passwords, values["dashboard_token"])
    try:
        yield s
    finally:
        # As `docker compose down`: the dependents first, Redis last.
        for name in reversed(list(s.procs)):
            s.stop(name, timeout=30)
        forwarder.kill()
        holder.kill()
        forwarder.wait()
        holder.wait()


def ledger(stack: Stack) -> Ledger:
    """The ledger through Redis' published port, as `farm status` on the host reads it
    (as the farm-operator ACL user, as the README's host commands do)."""
    port = int(published(stack.model, "redis")[0].split(":")[1])
    url = f"redis://farm-operator:{stack.passwords['operator']}@127.0.0.1:{port}/0"
    return Ledger(parse_redis_url(url).client(), FAST)


def records(led: Ledger) -> list[JobRecord]:
    return led.jobs(list(led.iter_jobs(RUN)))


def try_records(led: Ledger) -> list[JobRecord]:
    """The run's jobs, or none while Redis is away (it is restarted on purpose)."""
    import redis

    try:
        return records(led)
    except redis.RedisError:
        return []


def http_status(url: str) -> int:
    """A GET's status, redirects not followed (the login answers with one)."""

    class Stay(urllib.request.HTTPRedirectHandler):
        def redirect_request(self, *args: Any, **kwargs: Any) -> None:
            return None

    try:
        with urllib.request.build_opener(Stay).open(url, timeout=30) as resp:
            return resp.status
    except urllib.error.HTTPError as err:
        return err.code


def start_redis(stack: Stack) -> None:
    stack.start("redis", "redis")
    wait_for(
        lambda: stack.alive("redis") and stack.healthy("redis", "redis"),
        60,
        "Redis to be healthy",
        poll=0.3,
    )


def test_the_compose_stack_renders_through_a_worker_stop_and_a_redis_restart(
    stack: Stack,
) -> None:
    start_redis(stack)
    stack.start("sim-worker", "sim-worker")
    stack.start("worker", "worker-1")
    stack.start("dashboard", "dashboard")

    # The README's submit, through the cli service (`docker compose run --rm cli ...`).
    line = howto_line("docker compose run --rm cli submit", README)
    words = shlex.split(line)
    submit_args = words[words.index("cli") + 1 :]
    assert submit_args[submit_args.index("--run") + 1] == RUN
    stack.start("cli", "cli", [*submit_args, *TINY])
    assert stack.procs["cli"].wait(timeout=300) == 0, stack.tail("cli")

    led = ledger(stack)
    assert records(led), "the submit planned nothing"

    def rendering() -> JobRecord | None:
        stack.alive("worker-1")
        for r in try_records(led):
            running = r.state is JobState.RUNNING and r.token and not is_simulation(r.id)
            if running and blender_processes(r.token or "-"):
                return r
        return None

    first = wait_for(rendering, 600, "a Blender render of the first render worker", poll=0.05)
    assert isinstance(first, JobRecord)
    # `docker compose stop worker` / a node drain: SIGTERM, the job handed back.
    assert stack.stop("worker-1") == 0, stack.tail("worker-1")
    assert not blender_processes(first.token or "-"), "Blender outlived its worker"
    (handed_back, *_) = led.attempts(first.id)
    assert (handed_back.token, handed_back.outcome) == (first.token, "released"), handed_back
    stack.start("worker", "worker-2")

    def rerendering() -> JobRecord | None:
        stack.alive("worker-2")
        r = next((r for r in try_records(led) if r.id == first.id), None)
        again = r and r.state is JobState.RUNNING and r.token and r.token != first.token
        if again and blender_processes(r.token or "-"):
            return r
        return None

    wait_for(rerendering, 300, "the new render worker to render the job again", poll=0.05)
    # A Redis crash mid-render, then `restart: unless-stopped` on the same volume.
    stack.stop("redis", signal.SIGKILL)
    start_redis(stack)

    def finished() -> list[JobRecord] | None:
        for name in ("sim-worker", "worker-2", "dashboard"):
            stack.alive(name)
        recs = try_records(led)
        if recs and all(r.state in (JobState.SUCCEEDED, JobState.FAILED) for r in recs):
            return recs
        return None

    recs = wait_for(finished, 600, "every job to end", poll=0.5)
    assert isinstance(recs, list)
    assert all(r.state is JobState.SUCCEEDED for r in recs), [
        (r.id, r.state, r.message) for r in recs
    ]
    # Each stage ran on its own service (a worker's name starts with its host name).
    for r in recs:
        (done,) = [a for a in led.attempts(r.id) if a.outcome == "succeeded"]
        service = "sim-worker" if is_simulation(r.id) else "worker"
        assert done.worker.startswith(f"{service}-"), (r.id, done.worker)
        assert "-cpu-" in done.worker, f"{done.worker}: not on the CPU"
    # Every video whole: the frames of its manifest present, their checksums matching.
    renders = [r for r in recs if not is_simulation(r.id)]
    assert renders and len(renders) < len(recs), "a split run: simulations and renders"
    on_disk = {p.parent for p in stack.out.glob("*/*/*/meta.json")}
    videos = {stack.out / Path(r.output).relative_to("/farm/out") for r in renders}
    assert on_disk == videos
    for video in videos:
        assert verify_checksums(video) == [], video
        m = read_manifest(video)
        assert [f.frame for f in m.frames] == m.result.frames_written
        assert m.frames and all((video / f.image).is_file() for f in m.frames), video
    staging = stack.out / STAGING
    assert not staging.exists() or list(staging.iterdir()) == [], "staging leftovers"

    # The dashboard, on its published port; its token never in any output.
    url = "http://{}:{}/".format(*published(stack.model, "dashboard")[0].split(":")[:2])
    with urllib.request.urlopen(url, timeout=30) as page:
        assert page.status == 200
        assert RUN in page.read().decode()
    # The token it holds is the secret file's: the login link takes that one only.
    assert http_status(f"{url}login?token={secrets.token_hex(24)}") == 403
    assert http_status(f"{url}login?token={stack.token}") == 303
    for name in stack.procs:
        assert stack.token not in stack.log(name).read_text(errors="replace"), name
        for password in stack.passwords.values():
            assert password not in stack.log(name).read_text(errors="replace"), name
