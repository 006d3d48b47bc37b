"""A split run through real Celery workers: one ``farm worker --stages simulate`` and
one ``--stages render`` on a real redis-server, Blender with tiny settings.

- Its videos are the combined run's (the same run name, hence the same seeds, in a
  ledger of its own, rendered by one ``--stages all`` worker), frame for frame; the
  simulation ran on the simulate worker only, the renders on the render worker only,
  and no render ran the cloth solver (no settle, no simulation in its timings).
- Two variants give two videos of different colours from one cloth track.
- A simulation worker killed mid-simulation: the simulation runs again (its lease
  expires), the renders once. A render worker killed mid-render: the render runs again,
  the simulation is not repeated.
- Messages go to the stage's own queue; a simulation published to the combined queue
  (which render workers take too) is rerouted by the render worker, not run there.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from farm_testing import (
    FAST,
    blender_processes,
    queue_length,
    small_run,
    stop_workers,
    wait_for,
)

from farm.broker.celery_app import make_celery, publish_jobs, stage_queue
from farm.broker.connection import parse_redis_url
from farm.broker.embedded_redis import EmbeddedRedis
from farm.broker.queues import queue_keys
from farm.contract import JobResult, JobStage
from farm.local.run import LocalWorker, start_local_worker
from farm.scheduler.connection import LedgerConnection, connect
from farm.scheduler.ledger import JobState
from farm.scheduler.submit import submit_run

pytestmark = [pytest.mark.redis, pytest.mark.blender]

SOLO = "outdoors_solo_00"
RUN = "st"
SIM = f"{RUN}/train/{SOLO}_s0_f00000.sim"
V0 = f"{RUN}/train/{SOLO}_s0_f00000"
V1 = f"{V0}_v1"


@pytest.fixture
def ledgers(tmp_path: Path) -> Iterator[tuple[LedgerConnection, str]]:
    srv = EmbeddedRedis(tmp_path / "redis").start()
    conn = connect(srv.url, settings=FAST)
    yield conn, srv.url
    conn.close()
    srv.close()


def _submit(conn: LedgerConnection, sample_root, out: Path, frames: int = 3, **kw: object) -> None:
    run = small_run(
        RUN, sample_root.dataset_root, sample_root.smpl_dir, out, frame_limit=frames,
        sequences=(SOLO,), resolution_scale=0.5, **kw,
    )  # fmt: skip
    submit_run(conn.ledger, run, conn.publisher)


def _done(conn: LedgerConnection, ids: list[str], timeout: float, what: str) -> None:
    wait_for(lambda: all(conn.ledger.state(i) is JobState.SUCCEEDED for i in ids), timeout, what)


def _result(conn: LedgerConnection, job_id: str) -> JobResult:
    rec = conn.ledger.job(job_id)
    assert rec is not None and rec.raw.get("result"), job_id
    return JobResult.model_validate_json(rec.raw["result"])


def _frames(out: Path, video: str) -> list[np.ndarray]:
    folder = out / "train" / SOLO / video
    return [cv2.imread(str(p)).astype(float) for p in sorted(folder.glob("image_*.jpg"))]


def test_a_split_run_on_two_kinds_of_workers_matches_the_combined_run(
    sample_root, tmp_path: Path
) -> None:
    split_srv = EmbeddedRedis(tmp_path / "redis-split").start()
    comb_srv = EmbeddedRedis(tmp_path / "redis-comb").start()
    split, comb = connect(split_srv.url, settings=FAST), connect(comb_srv.url, settings=FAST)
    workers: list[LocalWorker] = []
    try:
        _submit(split, sample_root, tmp_path / "split", variants=2)
        _submit(comb, sample_root, tmp_path / "comb")
        # The simulation waits in its own queue; nothing is planned for the renders yet.
        r = split.client
        assert queue_length(r, FAST.queue) == 1
        assert r.llen(stage_queue(FAST.queue, "simulate") + "\x06\x166") == 1
        assert [i for i, _ in split.ledger.state_members(RUN, JobState.QUEUED)] == [SIM]
        logs = tmp_path / "logs"
        workers += [
            start_local_worker(split_srv.url, "sim-w", FAST, logs, stages="simulate"),
            start_local_worker(split_srv.url, "render-w", FAST, logs, stages="render"),
            start_local_worker(comb_srv.url, "all-w", FAST, logs),
        ]
        _done(split, [SIM, V0, V1], 600, f"the split run (logs in {logs})")
        _done(comb, [V0], 600, f"the combined run (logs in {logs})")
        assert [a.worker.split(":")[0] for a in split.ledger.attempts(SIM)] == ["sim-w"]
        for v in (V0, V1):
            assert [a.worker.split(":")[0] for a in split.ledger.attempts(v)] == ["render-w"]
            res = _result(split, v)
            assert res.stage is JobStage.RENDER
            assert res.timings.settle_s == 0 and res.timings.simulate_s == 0
        sim, v0, v1, both = (_result(split, SIM), _result(split, V0), _result(split, V1),
                             _result(comb, V0))  # fmt: skip
        assert sim.stage is JobStage.SIMULATE and sim.timings.render_s == 0
        assert v0.cloth_track_sha256 == v1.cloth_track_sha256 == sim.cloth_track_sha256
        assert both.timings.simulate_s > 0 and both.stage is JobStage.ALL
        assert v0.frames_written == both.frames_written == sim.frames_written
        assert v0.blanket_color == both.blanket_color != v1.blanket_color
        a, b = (
            _frames(tmp_path / "split", V0.rsplit("/", 1)[1]),
            _frames(tmp_path / "comb", V0.rsplit("/", 1)[1]),
        )
        assert len(a) == len(b) == 3
        for fa, fb in zip(a, b, strict=True):
            assert np.abs(fa - fb).mean() < 0.5
        c = _frames(tmp_path / "split", V1.rsplit("/", 1)[1])
        assert len(c) == 3 and np.abs(c[0] - a[0]).mean() > 0.5
        # The split run's ledger: one simulation, two videos, no follow-up from a render.
        counts = split.ledger.counts(RUN)
        assert counts["succeeded"] == 3 and sum(counts.values()) == 3
        assert split.ledger.job(V0).follow_up is None  # type: ignore[union-attr]
    finally:
        stop_workers(*workers)
        split.close()
        comb.close()
        split_srv.close()
        comb_srv.close()


def _kill_when_blender_runs(w: LocalWorker, conn: LedgerConnection, job_id: str) -> None:
    """SIGKILL the worker's whole process group (a lost machine) while Blender runs
    ``job_id``'s attempt."""
    rec = wait_for(
        lambda: (r := conn.ledger.job(job_id)) and r.state is JobState.RUNNING and r.token and r,
        300,
        f"{job_id} to start",
        poll=0.05,
    )
    wait_for(lambda: blender_processes(rec.token), 60, "its Blender", poll=0.05)  # type: ignore[union-attr]
    os.killpg(w.proc.pid, signal.SIGKILL)
    w.proc.wait()


def test_a_killed_simulation_worker_repeats_the_simulation_only(
    sample_root, ledgers: tuple[LedgerConnection, str], tmp_path: Path
) -> None:
    conn, url = ledgers
    _submit(conn, sample_root, tmp_path / "out", frames=6, variants=2)
    logs = tmp_path / "logs"
    doomed = start_local_worker(url, "sim-1", FAST, logs, stages="simulate")
    workers = [doomed]
    try:
        _kill_when_blender_runs(doomed, conn, SIM)
        workers += [
            start_local_worker(url, "sim-2", FAST, logs, stages="simulate"),
            start_local_worker(url, "render-1", FAST, logs, stages="render"),
        ]
        _done(conn, [SIM, V0, V1], 600, f"the run after the kill (logs in {logs})")
        sims = conn.ledger.attempts(SIM)
        assert [a.outcome for a in sims][-1] == "succeeded" and len(sims) == 2
        assert sims[0].worker.startswith("sim-1") and sims[1].worker.startswith("sim-2")
        assert len(conn.ledger.attempts(V0)) == len(conn.ledger.attempts(V1)) == 1
    finally:
        stop_workers(*workers[1:])


def test_a_killed_render_worker_repeats_the_render_only(
    sample_root, ledgers: tuple[LedgerConnection, str], tmp_path: Path
) -> None:
    conn, url = ledgers
    _submit(conn, sample_root, tmp_path / "out", frames=6, split_stages=True)
    logs = tmp_path / "logs"
    sim = start_local_worker(url, "sim-1", FAST, logs, stages="simulate")
    doomed = start_local_worker(url, "render-1", FAST, logs, stages="render")
    workers = [sim]
    try:
        _kill_when_blender_runs(doomed, conn, V0)
        workers.append(start_local_worker(url, "render-2", FAST, logs, stages="render"))
        _done(conn, [SIM, V0], 600, f"the run after the kill (logs in {logs})")
        assert len(conn.ledger.attempts(SIM)) == 1
        renders = conn.ledger.attempts(V0)
        assert len(renders) == 2 and renders[1].worker.startswith("render-2")
        assert renders[-1].outcome == "succeeded"
    finally:
        stop_workers(*workers)


def test_a_simulation_published_to_the_render_workers_queue_is_rerouted_not_run(
    sample_root, ledgers: tuple[LedgerConnection, str], tmp_path: Path
) -> None:
    """A publisher without the ledger's routes (by hand, an older farm) puts every
    message on the combined queue, which render workers also take. The render worker
    must send the simulation to its own queue, not simulate on a GPU node."""
    conn, url = ledgers
    out = tmp_path / "out"
    run = small_run(
        RUN, sample_root.dataset_root, sample_root.smpl_dir, out, frame_limit=2,
        sequences=(SOLO,), resolution_scale=0.5,  split_stages=True,
    )  # fmt: skip
    app = make_celery(parse_redis_url(url), FAST)
    submit_run(conn.ledger, run, lambda ids: publish_jobs(app, ids, FAST.queue))
    on_combined = sum(conn.client.llen(k) for k in queue_keys(FAST.queue))
    assert on_combined == 1  # on the combined jobs' own queue
    logs = tmp_path / "logs"
    workers = [start_local_worker(url, "render-w", FAST, logs, stages="render")]
    try:
        wait_for(
            lambda: queue_length(conn.client, stage_queue(FAST.queue, "simulate")) == 1,
            120,
            f"the render worker to reroute the simulation (logs in {logs})",
        )
        assert conn.ledger.state(SIM) is JobState.QUEUED and not conn.ledger.attempts(SIM)
        workers.append(start_local_worker(url, "sim-w", FAST, logs, stages="simulate"))
        _done(conn, [SIM, V0], 600, f"the run (logs in {logs})")
        assert [a.worker.split(":")[0] for a in conn.ledger.attempts(SIM)] == ["sim-w"]
        assert [a.worker.split(":")[0] for a in conn.ledger.attempts(V0)] == ["render-w"]
    finally:
        stop_workers(*workers)
