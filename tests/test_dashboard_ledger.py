"""The dashboard's hold on a local run's ledger, with real processes throughout.

A dashboard is left open on a real ``farm run`` of the sample (embedded Redis, a real
worker, Blender with tiny settings) while the run ends. From then on the dashboard
serves the run's data with a Redis server of its own, started from whichever thread
noticed the run's server was gone: a request thread of the web server's pool, which
exits once it has been idle for ten seconds. Linux sends a child's parent-death signal
when the *thread* that started it exits, so that server used to die about a minute
later, again and again, each time on a new socket path that ``farm logs`` and attached
clients had never heard of.

- The first test keeps asking for a job's page and its log, in bursts that make the
  pool start and retire threads, round after round, with the run's overview left open
  in Chromium all along, and checks that the server (its pid, its socket) never
  changes and that ``farm logs`` finds it; at the end the page left open is still
  live, and the job's page and its whole log open from it. Then it kills the
  dashboard with SIGKILL, and the server must die with it.
- The second resumes the run with ``farm run`` while a dashboard holds its data (it
  used to be refused, naming the dashboard's pid as "another local run"); the
  dashboard goes on serving afterwards, on the same socket.
- Two quick ones check the cause directly: a server started from a thread that exits
  lives on, and one run's data has one socket path and at most one server.
- The last has two runs, in two ledgers, write the same video name into one output
  root: the run whose job failed must not show the other run's video on its job page
  or its review page, in Chromium.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
import uuid
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

import cv2
import httpx
import numpy as np
import psutil
import pytest
from anyio._backends._asyncio import WorkerThread
from farm_testing import FARM, free_port, start_redis, wait_for

from farm.broker.embedded_redis import EmbeddedRedis, EmbeddedRedisError
from farm.contract import FailureClass, JobResult, StopReason
from farm.scheduler.ledger import JobState, Ledger
from farm.scheduler.plan import RunSettings, make_job
from farm.settings import FarmSettings
from farm.storage.layout import ManifestFrame, write_manifest

pytestmark = pytest.mark.redis

RUN = "watched"
SEQUENCE = "outdoors_solo_00"
JOB = f"{RUN}/train/{SEQUENCE}_s0_f00000"
TOKEN = "test-token-" + uuid.uuid4().hex
#: anyio retires a worker thread of the web server's pool once it has been idle this
#: long (10 s): every round below leaves the pool idle for longer than that, so the
#: threads of each burst, the one that started the dashboard's Redis among them, exit
#: before the next (the test checks that the thread count falls). The server dying with
#: such a thread is what it guards against; rounds, not minutes, are what count.
POOL_IDLE_S = float(WorkerThread.MAX_IDLE_TIME)
ROUND_PAUSE_S = POOL_IDLE_S + 2.0
ROUNDS = 4
BURST = 6
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run"]


def _env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k != "FARM_REDIS_URL"}


def _info(out: Path) -> dict:
    return json.loads((out / ".farm" / "redis.json").read_text())


def _gone(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


@dataclass
class Dash:
    """A ``farm dashboard --farm-out OUT`` process and its address."""

    proc: subprocess.Popen[bytes]
    url: str
    log: Path

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def get(self, path: str) -> httpx.Response:
        return httpx.get(self.url + path, follow_redirects=True, timeout=60)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
        self.proc.wait(timeout=60)


def start_dashboard(out: Path, logs: Path, *extra: str) -> Dash:
    port = free_port()
    log = logs / f"dashboard-{port}.log"
    with log.open("w") as fh:
        proc = subprocess.Popen(
            [*FARM, "dashboard", "--port", str(port), "--token", TOKEN, "--poll", "1", *extra],
            stdout=fh, stderr=subprocess.STDOUT, env=_env(),
        )  # fmt: skip
    dash = Dash(proc, f"http://127.0.0.1:{port}", log)

    def up() -> bool:
        if proc.poll() is not None:
            raise AssertionError(f"farm dashboard exited:\n{dash.text()}")
        try:
            return httpx.get(dash.url + "/", timeout=5).status_code < 500
        except httpx.HTTPError:
            return False

    wait_for(up, 90, "the dashboard to answer")
    return dash


@dataclass
class Watched:
    out: Path
    run_cmd: list[str]
    dash: Dash
    logs: Path


def _worker_of(run: subprocess.Popen[bytes]) -> psutil.Process | None:
    if run.poll() is not None:
        raise AssertionError("farm run exited before its worker started")
    for p in psutil.Process(run.pid).children():
        try:
            if "farm.worker" in p.cmdline():
                return p
        except psutil.NoSuchProcess:
            continue
    return None


@pytest.fixture(scope="module")
def watched(sample_root, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Watched]:
    """A real ``farm run`` of one sample sequence, with a dashboard opened while it ran
    (it read the run's own server), then the run's end."""
    base = tmp_path_factory.mktemp("watched")
    out = base / "out"
    cmd = [
        *FARM, "run", str(sample_root.dataset_root), "--smpl", str(sample_root.smpl_dir),
        "--out", str(out), "--run", RUN, "--sequence", SEQUENCE, "--workers", "1",
        "--profile", "fast", "--grid", "10", "--settle", "2", "--settle-max", "2",
        "--scale", "0.25", "--samples", "4", "--frames", "2",
    ]  # fmt: skip
    run_log = base / "run.log"
    with run_log.open("w") as fh:
        run = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=_env())
    dash: Dash | None = None
    try:
        # Hold the worker (its whole process group) so the run cannot end before the
        # dashboard has attached to it.
        worker = wait_for(lambda: _worker_of(run), 120, "the run's worker")
        os.killpg(worker.pid, signal.SIGSTOP)  # type: ignore[union-attr]
        try:
            dash = start_dashboard(out, base, "--farm-out", str(out))
            assert dash.get(f"/runs/{RUN}").status_code == 200, dash.text()
            assert _info(out)["owner_pid"] == run.pid  # the dashboard reads the run's server
            assert f"{out / '.farm' / 'redis.json'})" in dash.text()
        finally:
            os.killpg(worker.pid, signal.SIGCONT)  # type: ignore[union-attr]
        assert run.wait(timeout=600) == 0, run_log.read_text()
        yield Watched(out, cmd, dash, base)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
        if dash is not None and dash.proc.poll() is None:
            dash.proc.kill()
            dash.proc.wait()


def _burst(dash: Dash, paths: list[str]) -> list[httpx.Response]:
    """``BURST`` requests at once: the web server's pool starts threads for them."""
    with ThreadPoolExecutor(BURST) as pool:
        return list(pool.map(dash.get, (paths * BURST)[:BURST]))


@pytest.mark.blender
@pytest.mark.browser
@pytest.mark.slow
def test_the_dashboard_keeps_one_redis_for_the_ended_run_and_it_dies_with_it(
    watched: Watched,
) -> None:
    dash, out = watched.dash, watched.out
    page = dash.get(f"/job/{JOB}")  # the first request after the run ended reconnects
    assert page.status_code == 200, dash.text()
    info = _info(out)
    assert info["owner_pid"] == dash.proc.pid and info["held_by"] == "farm dashboard"
    server_pid, sock = info["pid"], info["socket"]
    assert len(sock) < 108 and Path(sock).is_socket()
    assert "BLANKETGEN_PROGRESS" in page.text  # the log's tail is on the job's page
    log_url = f"/files/{quote(RUN)}/.farm/logs/{RUN}/train/{SEQUENCE}_s0_f00000.attempt1.log"
    paths = [f"/job/{JOB}", log_url, f"/job-partial/{JOB}", f"/runs/{RUN}/jobs"]
    from playwright.sync_api import sync_playwright

    pw = sync_playwright().start()
    browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
    try:
        _watch(dash, out, paths, server_pid, sock, info, browser)
    finally:
        browser.close()
        pw.stop()
    # However the dashboard ends, its server goes with it.
    dash.proc.kill()
    dash.proc.wait()
    wait_for(lambda: _gone(server_pid), 30, "the dashboard's Redis to exit with it")


def _watch(
    dash: Dash, out: Path, paths: list[str], server_pid: int, sock: str, info: dict, browser
) -> None:  # noqa: ANN001 - a playwright Browser
    """Ask for the pages in ROUNDS bursts, each followed by a pause that lets the pool
    retire its threads, with a job page left open in Chromium
    all along (its live region polling); the server must never change, and the page
    and the log are still served at the end."""
    errors: list[str] = []
    ctx = browser.new_context()
    pg = ctx.new_page()
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    pg.goto(f"{dash.url}/login?token={TOKEN}")
    pg.goto(f"{dash.url}/runs/{RUN}")  # the overview polls its fragment all along
    pg.evaluate("window.__leftOpen = true")
    started, retired = time.monotonic(), 0
    dashboard = psutil.Process(dash.proc.pid)
    for rounds in range(ROUNDS):
        for r in _burst(dash, paths):
            assert r.status_code == 200, f"{r.url}: {r.status_code} {r.text[:300]}"
        busy = dashboard.num_threads()
        assert psutil.Process(server_pid).is_running() and not _gone(server_pid)
        now = _info(out)
        assert (now["pid"], now["socket"]) == (server_pid, sock), (
            f"after {time.monotonic() - started:.0f} s the dashboard's Redis changed:"
            f" {info} -> {now}"
        )
        if rounds == ROUNDS // 2:
            # Another operator command finds the same server, at the same address.
            res = subprocess.run(
                [*FARM, "logs", JOB, "--farm-out", str(out)],
                capture_output=True, text=True, timeout=120, env=_env(),
            )  # fmt: skip
            assert res.returncode == 0, res.stdout + res.stderr
            assert "BLANKETGEN_PROGRESS" in res.stdout
            assert _info(out)["pid"] == server_pid
        time.sleep(ROUND_PAUSE_S)
        retired += dashboard.num_threads() < busy  # the pool let the burst's threads go
    assert retired >= ROUNDS - 1, f"the pool retired its threads in {retired} of {ROUNDS} rounds"
    # The overview left open all along is still the same page, still live...
    assert pg.evaluate("window.__leftOpen === true")
    with pg.expect_response(lambda r: "/partial/overview" in r.url and r.status in (200, 304)):
        pass
    assert pg.locator("#summary [data-state=succeeded]").inner_text() == "1"
    # ...and the job's page and its log, opened from it, are served.
    pg.goto(f"{dash.url}/job/{JOB}")
    assert "BLANKETGEN_PROGRESS" in pg.locator("#log-tail").inner_text()
    with pg.expect_popup() as popup:
        pg.click("text=whole file")
    log = popup.value
    log.wait_for_load_state()
    assert "BLANKETGEN_PROGRESS" in log.content()
    assert errors == [], errors
    assert _info(out)["pid"] == server_pid
    ctx.close()


@pytest.mark.blender
def test_farm_run_resumes_while_a_dashboard_holds_the_ended_run(watched: Watched) -> None:
    out = watched.out
    dash = start_dashboard(out, watched.logs, "--farm-out", str(out))
    try:
        info = _info(out)
        assert info["owner_pid"] == dash.proc.pid  # the dashboard serves the run's data
        res = subprocess.run(
            watched.run_cmd, capture_output=True, text=True, timeout=600, env=_env()
        )
        text = res.stdout + res.stderr
        assert res.returncode == 0, text
        assert "(resumed)" in text and " 0 new" in text
        assert f"farm dashboard (pid {dash.proc.pid})" in text  # it says whose it took
        # The dashboard goes on: it serves the data again, on the same socket.
        page = dash.get(f"/job/{JOB}")
        assert page.status_code == 200 and "BLANKETGEN_PROGRESS" in page.text, dash.text()
        again = _info(out)
        assert again["owner_pid"] == dash.proc.pid and again["socket"] == info["socket"]
        assert _gone(info["pid"])  # the server it had before was shut down for the run
    finally:
        dash.stop()
    assert not (out / ".farm" / "redis.json").exists(), dash.text()


# -- the embedded server behind it -----------------------------------------------------


def test_a_server_started_from_a_short_lived_thread_outlives_the_thread(tmp_path: Path) -> None:
    """The cause of the dashboard's dying ledger, in one process: a server started from
    a thread that then exits (as a web server's pool thread does) must go on serving."""
    box: dict[str, EmbeddedRedis] = {}
    t = threading.Thread(target=lambda: box.setdefault("srv", EmbeddedRedis(tmp_path).start()))
    t.start()
    t.join()
    srv = box["srv"]
    try:
        time.sleep(2.0)  # the parent-death signal, if tied to the thread, has long arrived
        assert srv.running, f"redis-server exited with {srv.proc.returncode if srv.proc else None}"
        assert srv.client(retry=False).ping()
    finally:
        srv.close()


def test_one_run_data_dir_has_one_socket_and_one_server(tmp_path: Path) -> None:
    """Whoever serves a run's data next is found at the same address; a second server
    on data that one serves is refused (two would write one append-only file)."""
    data = tmp_path / ("a-long-folder-name-" * 4) / ".farm" / "redis"
    assert len(str(data)) > 107  # too long to hold the socket itself
    first = EmbeddedRedis(data).start()
    try:
        assert len(str(first.socket_path)) < 108
        second = EmbeddedRedis(data)
        assert second.socket_path == first.socket_path
        with pytest.raises(EmbeddedRedisError, match="already listens"):
            second.start()
        assert first.client(retry=False).ping()  # untouched by the refused one
        first.client().set("k", "v")
    finally:
        first.close()
    crashed = EmbeddedRedis(data).start()  # after a clean stop, on the same socket
    assert crashed.socket_path == first.socket_path and crashed.client().get("k") == "v"
    crashed.kill()  # a crash leaves the socket file behind
    assert crashed.socket_path.exists()
    again = EmbeddedRedis(data).start()
    try:
        assert again.client().get("k") == "v"
    finally:
        again.close()
    assert EmbeddedRedis(tmp_path / "other").socket_path != first.socket_path


# -- a failed job and another run's video of the same name ----------------------------


def _write_video(folder: Path, spec: object) -> None:
    """A promoted video as a worker leaves it: frames, a preview, the manifest last."""
    folder.mkdir(parents=True)
    img = np.zeros((64, 48, 3), np.uint8)
    img[:, :, 2] = 255
    assert cv2.imwrite(str(folder / "preview.jpg"), img)
    assert cv2.imwrite(str(folder / "image_00000.jpg"), img)
    assert cv2.imwrite(str(folder / "mask_00000.png"), img[:, :, 0])
    result = JobResult(
        spec_digest=spec.digest(),  # type: ignore[attr-defined]
        video=spec.video_name,  # type: ignore[attr-defined]
        frames_written=[0],
        stop_reason=StopReason.END_OF_SEQUENCE,
        blanket_color=(0.8, 0.2, 0.2),
    )
    frames = [ManifestFrame(frame=0, image="image_00000.jpg", mask="mask_00000.png", coverage=0.4)]
    write_manifest(folder, spec, result, frames)  # type: ignore[arg-type]


def _claim(led: Ledger, job_id: str) -> str:
    tok = uuid.uuid4().hex
    assert led.claim(job_id, "w1", tok).ok
    return tok


@pytest.mark.browser
@pytest.mark.smoke
def test_a_failed_jobs_page_does_not_show_another_runs_video(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    srv_a = start_redis(tmp_path / "redis-a")
    srv_b = start_redis(tmp_path / "redis-b")
    dash: Dash | None = None
    try:
        # Run "alpha" (its own ledger) rendered train/seqA_s0_f00000 into the root.
        alpha = RunSettings(
            name="alpha", dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=out
        )
        led_a = Ledger(srv_a.client(), FarmSettings())
        led_a.create_run(alpha)
        job_a = make_job(alpha, "train", "seqA", 0, 0, 10, 10)
        led_a.add_jobs([job_a], enqueue=True)
        video = out / "train" / "seqA" / "seqA_s0_f00000"
        _write_video(video, job_a.spec)
        tok = _claim(led_a, job_a.job_id)
        assert led_a.complete(job_a.job_id, tok, {"output": str(video), "frames_done": 1})[0]
        # Run "beta" (another ledger, the same root) failed the job of that name, and
        # rendered another video of its own.
        beta = RunSettings(
            name="beta", dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=out
        )
        led_b = Ledger(srv_b.client(), FarmSettings())
        led_b.create_run(beta)
        failed = make_job(beta, "train", "seqA", 0, 0, 10, 10)
        own = make_job(beta, "train", "seqB", 0, 0, 10, 10)
        led_b.add_jobs([failed, own], enqueue=True)
        tok = _claim(led_b, failed.job_id)
        assert led_b.fail(failed.job_id, tok, FailureClass.RENDER, "GPU fell over", final=True)
        own_video = out / "train" / "seqB" / "seqB_s0_f00000"
        _write_video(own_video, own.spec)
        tok = _claim(led_b, own.job_id)
        assert led_b.complete(own.job_id, tok, {"output": str(own_video), "frames_done": 1})[0]
        assert led_b.state(failed.job_id) is JobState.FAILED

        dash = start_dashboard(out, tmp_path, "--redis", srv_b.url)
        from playwright.sync_api import sync_playwright

        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                pg = browser.new_page()
                # beta's own video: its preview is shown (and loads).
                pg.goto(f"{dash.url}/job/{own.job_id}")
                pg.locator("img.preview").wait_for()
                pg.wait_for_function("document.querySelector('img.preview').naturalWidth > 0")
                # The failed job: alpha's video of the same name is not beta's.
                pg.goto(f"{dash.url}/job/{failed.job_id}")
                assert "GPU fell over" in pg.locator("#job-fields").inner_text()
                shown = pg.locator("img.preview")
                assert shown.count() == 0, shown.first.get_attribute("src")
                pg.goto(f"{dash.url}/runs/beta/review?show=all")
                srcs = [
                    pg.locator("img").nth(i).get_attribute("src") or ""
                    for i in range(pg.locator("img").count())
                ]
                assert not any("seqA_s0_f00000" in s for s in srcs), srcs
            finally:
                browser.close()
        for c in (led_a.r, led_b.r):
            c.close()
    finally:
        if dash is not None:
            dash.stop()
        srv_a.close()
        srv_b.close()
