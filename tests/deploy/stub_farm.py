"""A stand-in ``farm`` executable, so that the entry point and the Slurm script run for
real: it records its arguments and environment, holds inherited file descriptors (the
GPU lock) while it runs, and exits 0 on SIGTERM like a worker that handed its job back.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

STUB_FARM = """#!{python}
# Stand-in for `farm`: records its arguments and environment, holds inherited file
# descriptors (the GPU lock) while it runs, and exits 0 on SIGTERM like a worker
# that handed its job back (leaving <record>.term behind).
import json, os, signal, sys, time
out = os.environ["STUB_OUT"] + "." + str(os.getpid())
def term(*_):
    open(out + ".term", "w").write("released")
    sys.exit(0)
signal.signal(signal.SIGTERM, term)
json.dump({{"argv": sys.argv[1:], "env": dict(os.environ)}}, open(out + ".tmp", "w"))
os.replace(out + ".tmp", out + ".json")
if os.environ.get("STUB_EXIT_AT_ONCE"):
    sys.exit(0)
# A worker that stops on its own (a failed device probe) when given STUB_EXIT_IF_ARG,
# once STUB_EXIT_AFTER stand-ins (itself included) have started.
if os.environ.get("STUB_EXIT_IF_ARG") in sys.argv[1:]:
    prefix = os.path.basename(os.environ["STUB_OUT"]) + "."
    folder = os.path.dirname(os.environ["STUB_OUT"])
    def started():
        return [f for f in os.listdir(folder) if f.startswith(prefix) and f.endswith(".json")]
    while len(started()) < int(os.environ["STUB_EXIT_AFTER"]):
        time.sleep(0.05)
    sys.exit(int(os.environ["STUB_EXIT_CODE"]))
while True:
    time.sleep(0.05)
"""


@dataclass
class Stub:
    bin_dir: Path
    out: Path

    def env(self, **extra: str) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith(("FARM_", "AWS_", "SLURM_"))}
        env.pop("CUDA_VISIBLE_DEVICES", None)
        # The stand-in first, then this interpreter (the entry point calls python3).
        path = env.get("PATH", "/usr/bin:/bin")
        env["PATH"] = os.pathsep.join([str(self.bin_dir), str(Path(sys.executable).parent), path])
        env["STUB_OUT"] = str(self.out)
        env.update(extra)
        return env

    def records_by_pid(self) -> dict[int, dict[str, Any]]:
        return {
            int(p.name.split(".")[-2]): json.loads(p.read_text())
            for p in self.out.parent.glob(f"{self.out.name}.*.json")
        }

    def records(self) -> list[dict[str, Any]]:
        return [rec for _, rec in sorted(self.records_by_pid().items())]

    def wait_for_records(self, n: int, timeout: float = 20) -> list[dict[str, Any]]:
        deadline = time.monotonic() + timeout
        while len(got := self.records()) < n:
            if time.monotonic() > deadline:
                raise AssertionError(
                    f"the stand-in farm was started {len(got)} times, expected {n}"
                )
            time.sleep(0.05)
        return got


def start(cmd: list[str], env: dict[str, str]) -> subprocess.Popen[str]:
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.communicate(timeout=10)


def assert_not_in_argv(records: list[dict[str, Any]], *secrets: str) -> None:
    """No recorded command line carries a secret, whole or percent-encoded: argv is
    readable by every user of the host (/proc/PID/cmdline, ``ps``)."""
    from urllib.parse import quote

    assert records, "nothing was started"
    forms = {f for secret in secrets for f in (secret, quote(secret, safe=""))}
    for rec in records:
        for arg in rec["argv"]:
            leaked = [f for f in forms if f in arg]
            assert not leaked, f"a secret is on the command line: {rec['argv']}"
        assert "--redis" not in rec["argv"], rec["argv"]
