"""How fast the operator surfaces read a big run: ``farm status`` and the dashboard,
by a full scan and from the ledger's own counters, side by side in one run.

Plans a synthetic run of ``--jobs`` jobs (60 sequences, 3 splits) into an embedded
Redis, moves most of them through the ledger's real scripts (claim, heartbeat,
complete, fail, exclude) so every state is populated, checks that the overview from
the counters equals the overview from every job's row, then times both ways:

- before: :func:`~farm.operator.views.overview_by_scan` (every job's row through a
  :class:`~farm.operator.tracker.RunTracker`, the history scanned back for failures) over
  :class:`LegacyReads`, the ledger's reads as they were (one HMGET per job in a
  pipeline, one ZRANGE per state, whole events), which is what ``farm status`` and the
  dashboard's overview did;
- after: :func:`~farm.operator.views.overview` (the ledger's counters: a few reads
  whatever the run's size) and the tracker over today's reads (scripts that answer in
  one JSON text).

Rows: ``farm status --json`` as a new process (imports included; before: the same
imports and the old overview); an overview cold (a new tracker) and warm; the
dashboard's overview fragment cold (a new app, its first request: templates compiled,
nothing cached) and warm; the tracker's first refresh, one with nothing changed and one
after 1 % of the jobs finished; the job table's filter; the dashboard's job table and
review pages, warm. Prints a table.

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
from collections.abc import Iterable, Sequence
from pathlib import Path

from result_table import result_table
from rich.console import Console

from farm.broker.embedded_redis import EmbeddedRedis
from farm.contract import FailureClass
from farm.operator.tracker import RunTracker, filter_rows
from farm.operator.views import overview, overview_by_scan
from farm.scheduler.connection import LedgerConnection, connect
from farm.scheduler.ledger import Event, JobState, Ledger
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


class LegacyReads(Ledger):
    """The ledger's reads as a tracker without the counters makes them (the "before")."""

    def field_rows(
        self, ids: Sequence[str], names: Sequence[str], *, batch: int = 0
    ) -> list[dict[str, str | None]]:
        pipe = self.r.pipeline(transaction=False)
        for job_id in ids:
            pipe.hmget(self._job_key(job_id), list(names))
        return [dict(zip(names, row, strict=True)) for row in pipe.execute()]

    def states_members(
        self, run: str, states: Iterable[JobState] = tuple(JobState)
    ) -> dict[JobState, list[tuple[str, float]]]:
        out = {}
        for st in states:
            key = self._run_key(run, f"st:{JobState(st).value}")
            out[JobState(st)] = [
                (i, s / 1000.0) for i, s in self.r.zrange(key, 0, -1, withscores=True)
            ]
        return out

    def changes(
        self, run: str, *, after: str = "-", count: int = 5000
    ) -> tuple[str | None, int, list[tuple[str, float]]]:
        page = self.events(run, after=after, count=count)
        return (page[-1].id if page else None), len(page), [(e.job, e.ts) for e in page]

    def recent_failures(self, run: str, count: int = 10) -> list[Event] | None:
        return None  # scanned back through the history, as before


def legacy_connection(url: str) -> LedgerConnection:
    conn = connect(url)
    conn.__dict__["ledger"] = LegacyReads(conn.client, conn.settings)  # the cached_property
    return conn


#: ``farm status --json`` without the counters, in a new process: the CLI's imports, then
#: the overview from every job's row over the per-job reads.
LEGACY_STATUS = (
    "import sys; sys.path.insert(0, {bench!r}); from farm.cli import app; "
    "from bench_operator import legacy_connection; "
    "from farm.operator.tracker import RunTracker; "
    "from farm.operator.views import overview_by_scan; "
    "conn = legacy_connection(sys.argv[1]); "
    "print(overview_by_scan(RunTracker(conn.ledger, 'bench')).model_dump_json()); conn.close()"
)


def _comparable(ov: dict) -> dict:
    ov = {k: v for k, v in ov.items() if k not in ("at", "eta_s", "workers")}
    ov["throughput"] = {k: ov["throughput"][k] for k in ("jobs", "frames")}
    return ov


def _cold(fn, repeat: int = 3) -> float:  # noqa: ANN001
    return _timed(fn, repeat)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=100_000)
    args = ap.parse_args()
    console = Console(width=120)
    rows: list[tuple[str, str, str]] = []

    def row(label: str, before: float | None, after: float, unit: str = "s") -> None:
        def fmt(t: float) -> str:
            return f"{t * 1000:.1f} ms" if t < 1 else f"{t:.2f} s"

        rows.append((label, "same code" if before is None else fmt(before), fmt(after)))

    with (
        tempfile.TemporaryDirectory(prefix="bench-operator-") as tmp,
        EmbeddedRedis(Path(tmp) / "redis", appendfsync="no") as srv,
    ):
        led = Ledger(srv.client(), FarmSettings())
        old = LegacyReads(srv.client(), FarmSettings())
        run = RunSettings(
            name="bench", dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=Path(tmp)
        )
        t0 = time.perf_counter()
        ids = build(led, run, args.jobs)
        populate(led, ids)
        console.print(f"{len(ids)} jobs planned and moved in {time.perf_counter() - t0:.1f} s")
        fast = overview(RunTracker(led, "bench")).model_dump(mode="json")
        slow = overview_by_scan(RunTracker(old, "bench")).model_dump(mode="json")
        assert _comparable(fast) == _comparable(slow), "the counters disagree with the scan"
        console.print("overview from the counters == overview from every job's row: yes")

        # A new process as an installed farm starts one: bytecode compiled once (into a
        # cache of the bench's own, whatever PYTHONDONTWRITEBYTECODE says), so the
        # figure is imports and work, not compiling the modules again each time.
        env = {**os.environ, "PYTHONPYCACHEPREFIX": str(Path(tmp) / "pycache")}
        env.pop("FARM_REDIS_URL", None)
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        py = [sys.executable, "-c"]
        new_cmd = [*py, "from farm.cli import app; app(prog_name='farm')", "status", "--json",
                   "--redis", srv.url]  # fmt: skip
        old_cmd = [*py, LEGACY_STATUS.format(bench=str(Path(__file__).parent)), srv.url]
        outs = {}
        for key, cmd in (("before", old_cmd), ("after", new_cmd)):
            subprocess.run(cmd, check=True, capture_output=True, env=env)  # warm the cache
            outs[key] = _timed(
                lambda c=cmd: subprocess.run(c, check=True, capture_output=True, env=env),
                3 if key == "before" else 5,
            )
        imports = _timed(
            lambda: subprocess.run(
                [*py, "from farm.cli import app"], check=True, capture_output=True, env=env
            ),
            5,
        )
        row("farm status --json (new process)", outs["before"], outs["after"])
        row("  floor: a process that only imports farm.cli", None, imports)
        row(
            "overview, cold (a new tracker)",
            _cold(lambda: overview_by_scan(RunTracker(old, "bench"))),
            _cold(lambda: overview(RunTracker(led, "bench")), 5),
        )
        old_tracker, tracker = RunTracker(old, "bench"), RunTracker(led, "bench")
        overview_by_scan(old_tracker)
        overview(tracker)
        row(
            "overview, warm",
            _timed(lambda: overview_by_scan(old_tracker), 5),
            _timed(lambda: overview(tracker), 20),
        )

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            from fastapi.testclient import TestClient

        import farm.dashboard.routes.runs as run_routes
        from farm.dashboard.app import Dashboard, create_app

        def web(before: bool) -> tuple[TestClient, LedgerConnection]:
            conn = legacy_connection(srv.url) if before else connect(srv.url)
            return TestClient(create_app(Dashboard(conn=conn, token="t" * 20))), conn

        def first_fragment(before: bool) -> None:
            client, conn = web(before)
            client.get("/runs/bench/partial/overview").raise_for_status()
            conn.close()

        frag = "/runs/bench/partial/overview"
        pages = (("dashboard: job table page (failed), warm", "/runs/bench/jobs?state=failed"),
                 ("dashboard: review page, warm", "/runs/bench/review"))  # fmt: skip
        times: dict[str, dict[bool, float]] = {}
        new_overview = run_routes.overview
        for before in (True, False):
            # Before: the route's overview was the scan over every job's row.
            run_routes.overview = overview_by_scan if before else new_overview  # type: ignore[assignment]
            try:
                t = times.setdefault("cold", {})
                t[before] = _cold(lambda b=before: first_fragment(b), 3)
                client, conn = web(before)
                client.get(frag).raise_for_status()
                times.setdefault("warm", {})[before] = _timed(
                    lambda c=client: c.get(frag).raise_for_status(), 5 if before else 20
                )
                for label, path in pages:
                    client.get(path).raise_for_status()
                    times.setdefault(label, {})[before] = _timed(
                        lambda c=client, p=path: c.get(p).raise_for_status(), 5
                    )
                conn.close()
            finally:
                run_routes.overview = new_overview  # type: ignore[assignment]
        row(
            "dashboard: overview fragment, cold (new app)",
            times["cold"][True],
            times["cold"][False],
        )
        row("dashboard: overview fragment, warm", times["warm"][True], times["warm"][False])

        row(
            "tracker: first refresh (cold)",
            _cold(lambda: RunTracker(old, "bench").refresh(), 2),
            _cold(lambda: RunTracker(led, "bench").refresh(), 3),
        )
        old_tracker, tracker = RunTracker(old, "bench"), RunTracker(led, "bench")
        old_tracker.refresh()
        tracker.refresh()
        row(
            "tracker: refresh, nothing changed",
            _timed(old_tracker.refresh, 5),
            _timed(tracker.refresh, 5),
        )
        queued = [i for i, _ in led.state_members("bench", JobState.QUEUED)][: len(ids) // 100]
        for job_id in queued:
            tok = uuid.uuid4().hex
            led.claim(job_id, "bench-worker", tok)
            led.complete(job_id, tok, {"frames_done": 40})
        row(
            f"tracker: refresh after {len(queued)} jobs finished",
            _timed(old_tracker.refresh),
            _timed(tracker.refresh),
        )
        all_rows = tracker.refresh()
        t = _timed(lambda: filter_rows(all_rows.values(), state="failed", sequence="seq_07"), 5)
        row("job table filter (state=failed, one sequence)", None, t)
        for label, _ in pages:
            row(label, times[label][True], times[label][False])

    title = f"operator surfaces on {len(ids)} jobs (median)"
    columns = ("what", "before (scan, old reads)", "after (counters)")
    console.print(result_table(title, columns, rows))


if __name__ == "__main__":
    main()
