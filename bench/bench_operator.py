"""How fast the operator surfaces read a big run: ``farm status`` and the dashboard.

Plans a synthetic run of ``--jobs`` jobs (60 sequences, 3 splits) into an embedded
Redis, moves most of them through the ledger's real scripts (claim, heartbeat,
complete, fail, exclude) so every state is populated, then times:

1. the first refresh of a :class:`~farm.operator.views.RunTracker` (reads a few fields
   of every job) and a refresh with nothing changed (reads only the index sets and the
   running jobs);
2. a refresh after 1 % of the jobs finished meanwhile;
3. a whole :func:`~farm.operator.views.overview` (what ``farm status`` prints and the
   overview fragment polls), warm;
4. the job table's filter over every row;
5. the dashboard's overview fragment, job table page and review page over HTTP
   (in-process ASGI client), warm;
6. ``farm status --json`` as a fresh process (imports included).

Prints a table.

    .venv/bin/python bench/bench_operator.py [--jobs 100000]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
import warnings
from pathlib import Path

from rich.console import Console
from rich.table import Table

from farm.broker.embedded_redis import EmbeddedRedis
from farm.contract import FailureClass
from farm.operator.views import RunTracker, filter_rows, overview
from farm.scheduler.connection import connect
from farm.scheduler.ledger import JobState, Ledger
from farm.scheduler.plan import RunSettings, make_job
from farm.settings import FarmSettings

SPLITS = ("train", "validation", "test")
SEQUENCES = 60


def _timed(fn, repeat: int = 1) -> float:  # noqa: ANN001
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def build(led: Ledger, run: RunSettings, n_jobs: int) -> list[str]:
    per_seq = max(1, n_jobs // SEQUENCES)
    jobs = []
    for s in range(SEQUENCES):
        split = SPLITS[s % 3]
        for k in range(per_seq):
            subject, start = k % 2, 48 * (k // 2)
            jobs.append(make_job(run, split, f"seq_{s:02d}", subject, start, start + 48, 10**6))
    led.create_run(run)
    ids = led.add_jobs(jobs, enqueue=True)
    return ids


def populate(led: Ledger, ids: list[str]) -> None:
    """60 % succeeded, 2 % failed, 1 % excluded, 8 running, the rest queued."""
    n = len(ids)
    succ, fail, excl = int(n * 0.60), int(n * 0.02), int(n * 0.01)
    for i, job_id in enumerate(ids[: succ + fail]):
        tok = uuid.uuid4().hex
        led.claim(job_id, "bench-worker", tok)
        if i < succ:
            led.complete(job_id, tok, {"frames_done": 40, "stop_reason": "frame_limit"})
        else:
            led.fail(job_id, tok, FailureClass.SIMULATION, "blew up", final=True)
    for job_id in ids[succ + fail : succ + fail + excl]:
        led.exclude(job_id, "gt_error", who="bench")
    for job_id in ids[succ + fail + excl : succ + fail + excl + 8]:
        tok = uuid.uuid4().hex
        led.claim(job_id, "bench-worker", tok)
        led.heartbeat(job_id, tok, frames_done=10, frames_expected=48)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=100_000)
    args = ap.parse_args()
    console = Console()
    rows: list[tuple[str, str]] = []
    with (
        tempfile.TemporaryDirectory(prefix="bench-operator-") as tmp,
        EmbeddedRedis(Path(tmp) / "redis", appendfsync="no") as srv,
    ):
        led = Ledger(srv.client(), FarmSettings())
        run = RunSettings(
            name="bench", dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=Path(tmp)
        )
        t0 = time.perf_counter()
        ids = build(led, run, args.jobs)
        populate(led, ids)
        console.print(f"{len(ids)} jobs planned and moved in {time.perf_counter() - t0:.1f} s")

        tracker = RunTracker(led, "bench")
        rows.append(("tracker: first refresh (cold)", f"{_timed(tracker.refresh):.3f} s"))
        rows.append(("tracker: refresh, nothing changed", f"{_timed(tracker.refresh, 5):.3f} s"))
        queued = [i for i, _ in led.state_members("bench", JobState.QUEUED)][: len(ids) // 100]
        for job_id in queued:
            tok = uuid.uuid4().hex
            led.claim(job_id, "bench-worker", tok)
            led.complete(job_id, tok, {"frames_done": 40})
        rows.append(
            (
                f"tracker: refresh after {len(queued)} jobs finished",
                f"{_timed(tracker.refresh):.3f} s",
            )
        )
        rows.append(("overview (warm)", f"{_timed(lambda: overview(tracker), 5):.3f} s"))
        all_rows = tracker.refresh()
        t = _timed(lambda: filter_rows(all_rows.values(), state="failed", sequence="seq_07"), 5)
        rows.append(("job table filter (state=failed, one sequence)", f"{t:.3f} s"))

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            from fastapi.testclient import TestClient

        from farm.dashboard.app import Dashboard, create_app

        conn = connect(srv.url)
        web = TestClient(create_app(Dashboard(conn=conn, token="t" * 20)))
        web.get("/runs/bench/partial/overview")  # warm the tracker
        for label, path in (
            ("dashboard: overview fragment", "/runs/bench/partial/overview"),
            ("dashboard: job table page (failed)", "/runs/bench/jobs?state=failed"),
            ("dashboard: review page", "/runs/bench/review"),
        ):
            rows.append((label, f"{_timed(lambda p=path: web.get(p).raise_for_status(), 5):.3f} s"))
        conn.close()

        env = {**os.environ}
        env.pop("FARM_REDIS_URL", None)
        cmd = [sys.executable, "-c", "from farm.cli import app; app(prog_name='farm')"]
        t = _timed(
            lambda: subprocess.run(
                [*cmd, "status", "--json", "--redis", srv.url],
                check=True, capture_output=True, env=env,
            ),
            3,
        )  # fmt: skip
        rows.append(("farm status --json (new process)", f"{t:.2f} s"))

    table = Table(title=f"operator surfaces on {len(ids)} jobs (median)")
    table.add_column("what")
    table.add_column("time", justify="right")
    for r in rows:
        table.add_row(*r)
    console.print(table)


if __name__ == "__main__":
    main()
