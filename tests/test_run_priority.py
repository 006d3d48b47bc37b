"""A run's priority, with a real redis-server and kombu's own consumer (the code a
Celery worker takes messages with): the farm files each run's messages under its
priority, a worker takes the urgent run's jobs first whatever was published before,
and a change of priority moves the messages already waiting."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from farm_testing import FAST, queue_length, small_run, stop_workers, wait_for

from farm.broker.celery_app import (
    PRIORITY_STEPS,
    broker_job_ids,
    job_of_task,
    queue_key,
)
from farm.broker.embedded_redis import EmbeddedRedis
from farm.local.run import start_local_worker
from farm.operator import actions
from farm.scheduler.connection import LedgerConnection, connect
from farm.scheduler.ledger import JobState
from farm.scheduler.plan import RunSettings, make_job
from farm.scheduler.priority import RunPriority
from farm.scheduler.submit import submit_run

pytestmark = pytest.mark.redis


@pytest.fixture
def srv(tmp_path: Path) -> Iterator[EmbeddedRedis]:
    s = EmbeddedRedis(tmp_path / "redis").start()
    yield s
    s.close()


@pytest.fixture
def conn(srv: EmbeddedRedis) -> Iterator[LedgerConnection]:
    c = connect(srv.url, settings=FAST)
    yield c
    c.close()


def _run(conn: LedgerConnection, name: str, n: int, tmp_path: Path) -> list[str]:
    run = RunSettings(
        name=name, dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=tmp_path / name
    )
    conn.ledger.create_run(run)
    jobs = [make_job(run, "train", f"seq{i:02d}", 0, 0, 10, 10) for i in range(n)]
    conn.ledger.add_jobs(jobs, enqueue=True)
    return [j.job_id for j in jobs]


def _consume(conn: LedgerConnection, n: int) -> list[tuple[str, int]]:
    """The next ``n`` messages as a worker takes them: (job id, message priority)."""
    got = []
    with conn.celery.connection_for_read() as c:
        q = c.SimpleQueue(FAST.queue, no_ack=True)
        for _ in range(n):
            m = q.get(timeout=5)
            got.append((job_of_task(m.headers["id"]), m.properties["priority"]))
        q.close()
    return got


def test_the_urgent_runs_jobs_are_taken_first_whatever_was_published_before(
    conn: LedgerConnection, tmp_path: Path
) -> None:
    bulk = _run(conn, "bulk", 4, tmp_path)
    hot = _run(conn, "hot", 2, tmp_path)
    low = _run(conn, "later", 1, tmp_path)
    conn.ledger.set_run_priority("hot", RunPriority.URGENT, who="ops")
    conn.ledger.set_run_priority("later", RunPriority.LOW, who="ops")
    assert conn.publish(low) == 1
    assert conn.publish(bulk) == 4
    assert conn.publish(hot) == 2
    r = conn.client
    assert r.llen(queue_key(FAST.queue, 0)) == 2  # urgent: the queue's own list
    assert r.llen(queue_key(FAST.queue, RunPriority.NORMAL.broker_priority)) == 4
    assert queue_length(r, FAST.queue) == 7
    assert broker_job_ids(r, FAST.queue) == set(bulk + hot + low)
    got = _consume(conn, 7)
    assert [j for j, _ in got] == hot + bulk + low  # by priority, in order within one
    assert [p for _, p in got] == [0, 0, 6, 6, 6, 6, 9]


def test_a_new_priority_moves_the_runs_waiting_messages_and_nothing_else(
    conn: LedgerConnection, tmp_path: Path
) -> None:
    bulk = _run(conn, "bulk", 3, tmp_path)
    hot = _run(conn, "hot", 3, tmp_path)
    conn.publish(bulk)
    conn.publish(hot)
    # One of hot's messages has been taken by a worker meanwhile: it is not re-sent.
    r = conn.client
    normal = queue_key(FAST.queue, RunPriority.NORMAL.broker_priority)
    taken = next(
        raw for raw in r.lrange(normal, 0, -1)
        if job_of_task(json.loads(raw)["headers"]["id"]) == hot[-1]
    )  # fmt: skip
    assert r.lrem(normal, 1, taken) == 1
    before, moved = actions.set_priority(conn, "hot", "urgent", who="dana")
    assert before is RunPriority.NORMAL and moved == 2
    assert conn.ledger.run_priority("hot") is RunPriority.URGENT
    assert conn.ledger.run_priority_set_by("hot")[0] == "dana"  # type: ignore[index]
    assert queue_length(r, FAST.queue) == 5  # moved, not copied
    got = _consume(conn, 5)
    assert [j for j, _ in got] == hot[:2] + bulk
    assert [p for _, p in got] == [0, 0, 6, 6, 6]
    # Jobs published from now on go with the new priority too (e.g. a re-queue).
    conn.publish([hot[-1]])
    assert r.llen(queue_key(FAST.queue, 0)) == 1


def test_priorities_are_checked_and_every_level_uses_a_list_workers_read(
    conn: LedgerConnection, tmp_path: Path
) -> None:
    _run(conn, "bulk", 1, tmp_path)
    with pytest.raises(ValueError, match="priority must be one of"):
        actions.set_priority(conn, "bulk", "asap", who="x")
    with pytest.raises(LookupError, match="no run 'nope'"):
        actions.set_priority(conn, "nope", "high", who="x")
    assert {p.broker_priority for p in RunPriority} == set(PRIORITY_STEPS)
    assert RunPriority.parse(None) is RunPriority.NORMAL  # a run from before priorities
    conn.client.hset(f"{FAST.key_prefix}:run:bulk", "priority", "from-the-future")
    assert conn.ledger.broker_priorities(["bulk/train/seq00_s0_f00000"]) == [6]


def _farm(url: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(Path(sys.executable).parent / "farm"), *args, "--redis", url],
        capture_output=True, text=True, check=False, env={**os.environ, "COLUMNS": "200"},
    )  # fmt: skip


def test_farm_priority_on_the_command_line(
    conn: LedgerConnection, srv: EmbeddedRedis, tmp_path: Path
) -> None:
    ids = _run(conn, "hot", 2, tmp_path)
    conn.publish(ids)
    url = srv.url
    res = _farm(url, "priority", "URGENT", "--run", "hot", "--by", "ola", "--json")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout) == {
        "run": "hot", "priority": "urgent", "previous": "normal", "moved": 2, "by": "ola",
    }  # fmt: skip
    assert queue_length(conn.client, FAST.queue) == 2
    assert conn.client.llen(queue_key(FAST.queue, 0)) == 2
    status = json.loads(_farm(url, "status", "--run", "hot", "--json").stdout)
    assert status["priority"] == "urgent"
    assert "priority urgent" in _farm(url, "status", "--run", "hot").stdout
    bad = _farm(url, "priority", "asap", "--run", "hot")
    assert bad.returncode == 2 and "urgent" in bad.stderr, bad.stderr


@pytest.mark.blender
def test_a_real_worker_takes_the_urgent_run_first(sample_root, tmp_path: Path) -> None:
    """Two runs queued before any worker starts, the bulk one first; the other is made
    urgent: the worker's first job is the urgent run's."""
    srv = EmbeddedRedis(tmp_path / "redis").start()
    c = connect(srv.url, settings=FAST)
    w = None
    try:
        runs = {
            name: small_run(
                name,
                sample_root.dataset_root,
                sample_root.smpl_dir,
                tmp_path / name,
                frame_limit=2,
                sequences=(seq,),
                resolution_scale=0.25,
                grid=10,
                settle_frames=2,
            )  # fmt: skip
            for name, seq in (("bulk", "courtyard_pair_00"), ("hot", "outdoors_solo_00"))
        }
        submit_run(c.ledger, runs["bulk"], c.publisher)
        submit_run(c.ledger, runs["hot"], c.publisher)
        res = _farm(srv.url, "priority", "urgent", "--run", "hot")
        assert res.returncode == 0, res.stderr
        w = start_local_worker(srv.url, "prio-w", FAST, tmp_path / "logs")
        ids = [i for run in runs for i, _ in c.ledger.state_members(run, JobState.QUEUED)]
        assert len(ids) >= 3
        wait_for(
            lambda: all(c.ledger.state(i) is JobState.SUCCEEDED for i in ids),
            600,
            f"both runs (log {w.log_path})",
        )
        started = sorted((c.ledger.attempts(i)[0].started_at, i) for i in ids)
        assert started[0][1].startswith("hot/"), started
    finally:
        stop_workers(w)
        c.close()
        srv.close()
