"""Evidence of an out-of-memory kill: the cgroup's OOM counter, read before Blender
starts and after it died, and the failure class a death by a signal gets from it
(out of memory only with that evidence, a kill otherwise).
"""

from __future__ import annotations

import signal
from dataclasses import dataclass
from pathlib import Path

from farm.contract import FailureClass

#: Where the cgroup file systems are mounted. Read through :func:`cgroup_oom_counter`,
#: whose ``root`` parameter (and :attr:`~farm.worker.blender_call.BlenderCall.cgroup_root`)
#: lets a test point it at a fake tree.
CGROUP_ROOT = Path("/sys/fs/cgroup")
#: This process's cgroups, one ``id:controllers:path`` line per hierarchy.
PROC_SELF_CGROUP = Path("/proc/self/cgroup")


@dataclass(frozen=True)
class OomCounter:
    """One reading of a cgroup's out-of-memory counter: the file and its value.

    Two readings are comparable only when they come from the same file (a v2
    ``memory.events`` and a v1 ``memory.failcnt`` count different things)."""

    source: Path
    count: int


def _own_cgroup_paths(proc_cgroup: Path) -> tuple[str | None, str | None]:
    """(cgroup v2 path, cgroup v1 memory controller path) of this process, relative to
    their mounts; None where ``proc_cgroup`` names none (or cannot be read)."""
    v2 = v1 = None
    try:
        lines = proc_cgroup.read_text().splitlines()
    except OSError:
        return None, None
    for line in lines:
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        _, controllers, rel = parts
        if controllers == "":
            v2 = rel.lstrip("/")
        elif "memory" in controllers.split(","):
            v1 = rel.lstrip("/")
    return v2, v1


def _keyed_count(path: Path, key: str) -> int | None:
    """The value of ``key`` in a flat-keyed cgroup file (``key value`` per line)."""
    try:
        for line in path.read_text().splitlines():
            name, _, value = line.partition(" ")
            if name == key:
                return int(value)
    except (OSError, ValueError):
        return None
    return None


def _plain_count(path: Path) -> int | None:
    """The integer a one-value cgroup file holds (``memory.failcnt``)."""
    try:
        return int(path.read_text().strip())
    except (OSError, ValueError):
        return None


def cgroup_oom_counter(
    root: Path | None = None, *, proc_cgroup: Path = PROC_SELF_CGROUP
) -> OomCounter | None:
    """This process's cgroup out-of-memory counter, or None where none can be read.

    Blender runs in its worker's cgroup, so a kernel OOM kill of it is counted here:

    - cgroup v2: ``oom_kill`` in ``memory.events`` (hierarchical: kills in child groups
      count too);
    - cgroup v1: ``oom_kill`` in ``memory/.../memory.oom_control`` (kernel 4.13 and
      later), else ``memory/.../memory.failcnt`` (the times the limit was hit, the only
      evidence older kernels give).

    The process's own group (from ``/proc/self/cgroup``) is tried first, then the root
    of the mount, which is the container's own group under a cgroup namespace.
    """
    root = CGROUP_ROOT if root is None else root
    v2, v1 = _own_cgroup_paths(proc_cgroup)
    for rel in dict.fromkeys([v2, ""] if v2 else [""]):
        events = root / rel / "memory.events" if rel else root / "memory.events"
        count = _keyed_count(events, "oom_kill")
        if count is not None:
            return OomCounter(events, count)
    for rel in dict.fromkeys([v1, ""] if v1 else [""]):
        group = root / "memory" / rel if rel else root / "memory"
        control = group / "memory.oom_control"
        count = _keyed_count(control, "oom_kill")
        if count is not None:
            return OomCounter(control, count)
        failcnt = group / "memory.failcnt"
        count = _plain_count(failcnt)
        if count is not None:
            return OomCounter(failcnt, count)
    return None


def signal_death_class(
    signum: int, before: OomCounter | None, after: OomCounter | None
) -> FailureClass:
    """The failure class of a Blender process that died of ``signum`` without a result.

    Out of memory only with evidence: a SIGKILL while the cgroup's OOM counter (the same
    file, read before the start and after the death) went up. A SIGKILL without that
    evidence (no counter readable, e.g. no memory controller, or an unchanged one) is a
    kill like any other: a person's ``kill -9``, a container runtime, a host's own OOM
    killer outside this cgroup. Every other signal is a kill too.
    """
    if signum != signal.SIGKILL or before is None or after is None:
        return FailureClass.KILLED
    if before.source != after.source or after.count <= before.count:
        return FailureClass.KILLED
    return FailureClass.OUT_OF_MEMORY
