"""The dashboard in a real headless Chromium against a finished local run of the sample.

Once per module: a generated sample whose one walker has its ground truth displaced on
purpose (``farm sample --displace-gt``; the other subjects are intact), plus one
unreadable sequence, whose job fails as bad input, goes through a real ``farm run``
(embedded Redis, a real worker, Blender with tiny settings; the worker's 2D check
flags the displaced video as a ground-truth suspect); then ``farm dashboard
--farm-out OUT`` serves the ended run's ledger, and Debian's chromium, driven by
Playwright, works the pages like a reviewer: it reads the overview, finds the suspect
first on the review page with its reason and evidence image, excludes a video with the
keyboard (the export then skips it), includes it again, re-queues the failed job
(ledger ``queued`` and a message in the Celery queue). Actions without the token and
paths outside the output root are refused. Screenshots go to
``test-artifacts/screenshots/``.
"""

from __future__ import annotations

import http.client
import json
import os
import shutil
import subprocess
import sys
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from farm_testing import FARM, free_port, start_dashboard, wait_dashboard_answers, wait_for

from farm.broker.celery_app import broker_job_ids
from farm.broker.connection import parse_redis_url
from farm.contract import FailureClass
from farm.scheduler.ledger import JobState, Ledger
from farm.settings import FarmSettings
from farm.storage.paths import attempt_work_dir

pytestmark = [pytest.mark.redis, pytest.mark.blender]

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
SCREENSHOTS = Path(__file__).resolve().parents[1] / "test-artifacts" / "screenshots"
RUN = "dash"
TOKEN = "test-token-" + uuid.uuid4().hex
BROKEN = "broken_seq_00"
#: The walker of the one-subject sequence has its stored ground truth shifted 30 cm
#: sideways over frames 0-19 (the video is frames 0-5): its video is the suspect, the
#: pair's videos are intact.
DISPLACED = "outdoors_solo_00"
DISPLACED_FRAMES = range(0, 20)
DISPLACE_GT = f"{DISPLACED}:0:{DISPLACED_FRAMES[0]}-{DISPLACED_FRAMES[-1]}:0.3,0,0"


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real local farm run of a sample with one displaced ground truth, finished;
    returns its output root."""
    base = tmp_path_factory.mktemp("dashrun")
    sample = base / "sample"
    res = subprocess.run(
        [*FARM, "sample", str(sample), "--frames", "40", "--width", "180", "--height", "320",
         "--displace-gt", DISPLACE_GT],  # conftest's sample_root, displaced
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    dataset = sample / "3DPW"
    broken = dataset / "sequenceFiles" / "validation" / f"{BROKEN}.pkl"
    broken.parent.mkdir(parents=True, exist_ok=True)
    broken.write_bytes(b"this is not a pickle")
    out = base / "out"
    cmd = [
        *FARM, "run", str(dataset), "--smpl", str(sample / "smpl"), "--out", str(out),
        "--run", RUN, "--workers", "1", "--profile", "fast", "--grid", "10", "--settle", "2",
        "--settle-max", "2", "--scale", "0.25", "--samples", "4", "--frames", "6",
    ]  # fmt: skip
    # Six frames: the check needs five with evidence before it may flag a video.
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    # Exit status 1: the run finished with a failed job (the unreadable sequence).
    assert res.returncode == 1, res.stdout + res.stderr
    assert not (out / ".farm" / "redis.json").exists()  # the run's Redis is gone
    return out


@dataclass
class Served:
    url: str
    out: Path
    ledger: Ledger
    queue: str

    def job_ids(self, state: JobState) -> list[str]:
        return [i for i, _ in self.ledger.state_members(RUN, state)]


@pytest.fixture(scope="module")
def served(finished_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    """``farm dashboard --farm-out OUT`` on a free port (it serves the ended run's data)."""
    log = tmp_path_factory.mktemp("dashlog") / "dashboard.log"
    proc, url = start_dashboard(["--farm-out", str(finished_run)], TOKEN, log)
    wait_dashboard_answers(proc, url + "/", log)
    info = json.loads((finished_run / ".farm" / "redis.json").read_text())
    assert info["owner_pid"] == proc.pid and info["held_by"] == "farm dashboard"
    client = parse_redis_url(info["url"]).client()
    try:
        yield Served(url, finished_run, Ledger(client, FarmSettings()), FarmSettings().queue)
    finally:
        client.close()
        proc.terminate()
        proc.wait(timeout=60)
        assert not (finished_run / ".farm" / "redis.json").exists(), log.read_text()


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture()
def page(browser, served: Served) -> Iterator[object]:  # noqa: ANN001 - playwright Browser
    """A logged-in page (the login link sets the token cookie)."""
    ctx = browser.new_context(viewport={"width": 1440, "height": 1000})
    pg = ctx.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    pg.goto(f"{served.url}/login?token={TOKEN}")
    yield pg
    ctx.close()
    assert errors == [], f"JavaScript errors on the page: {errors}"


def _shot(pg, name: str) -> Path:  # noqa: ANN001
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / f"{name}.png"
    pg.screenshot(path=str(path), full_page=True)
    assert path.stat().st_size > 10_000
    return path


def _when_state(pg, kind: str, job: str, state: str, text_of: str = "") -> str:  # noqa: ANN001
    """Wait until the page shows ``job`` in ``state`` (set by the action's answer) and
    return the text of its ``text_of`` element, read at that moment: the live region
    may take the item out of a filtered view at its next poll."""
    handle = pg.wait_for_function(
        """([kind, job, state, sel]) => {
            const el = document.querySelector(`${kind}[data-job="${job}"]`);
            if (!el || el.dataset.state !== state) return false;
            return sel ? el.querySelector(sel).textContent : "ok";
        }""",
        arg=[kind, job, state, text_of],
    )
    return str(handle.json_value())


def _videos_with_frames(s: Served) -> list[str]:
    recs = s.ledger.jobs(s.job_ids(JobState.SUCCEEDED))
    return sorted(r.id for r in recs if r.frames_done > 0)


def test_overview_shows_the_ledgers_counts(page, served: Served) -> None:  # noqa: ANN001
    counts = served.ledger.counts(RUN)
    # The sample's subject tracks (one job each, or one per valid stretch) all
    # succeeded; the unreadable sequence's placeholder job failed as bad input.
    assert counts["failed"] == 1 and counts["succeeded"] >= 3
    assert sum(counts.values()) == counts["failed"] + counts["succeeded"]
    page.goto(f"{served.url}/runs/{RUN}")
    assert page.locator("#summary [data-count=total]").inner_text() == str(sum(counts.values()))
    for state, n in counts.items():
        assert page.locator(f"#summary [data-state={state}]").inner_text() == str(n), state
    assert page.locator("#failures-by-class [data-class=bad_input]").inner_text() == "1"
    row = page.locator("#by-split tr[data-group=validation]")
    assert row.locator("[data-state=failed]").inner_text() == "1"
    seq = page.locator(f"#by-sequence tr[data-group='validation/{BROKEN}']")
    assert seq.locator("[data-state=failed]").inner_text() == "1"
    frames = sum(r.frames_done for r in served.ledger.jobs(served.job_ids(JobState.SUCCEEDED)))
    assert page.locator("[data-count=frames-done]").inner_text() == str(frames)
    assert page.locator("[data-count=eta]").inner_text() == "done"
    assert "expected a pickle" in page.locator(".failures").inner_text()
    # The numbers are live: the fragment is polled (its first answer, 200, may come
    # before this line; later ones are 304 while nothing changes) and replaces itself.
    with page.expect_response(lambda r: "/partial/overview" in r.url and r.status in (200, 304)):
        pass
    _shot(page, "overview")


def test_job_detail_shows_attempts_timings_log_and_preview(page, served: Served) -> None:  # noqa: ANN001
    job_id = _videos_with_frames(served)[0]
    rec = served.ledger.job(job_id)
    assert rec is not None
    page.goto(f"{served.url}/job/{job_id}")
    attempts = page.locator("#attempts tbody tr")
    assert attempts.count() == len(served.ledger.attempts(job_id)) >= 1
    assert served.ledger.attempts(job_id)[-1].worker in attempts.last.inner_text()
    assert "succeeded" in attempts.last.inner_text()
    timings = page.locator("#timings").inner_text()
    for stage in ("prepare", "simulate", "render", "composite", "total"):
        assert stage in timings
    assert page.locator("[data-field=stop-reason]").inner_text().startswith(rec.stop_reason or "?")
    assert "BLANKETGEN_PROGRESS" in page.locator("#log-tail").inner_text()
    img = page.locator("img.preview")
    img.wait_for()
    page.wait_for_function("document.querySelector('img.preview').naturalWidth > 0")
    assert "preview.jpg" in (img.get_attribute("src") or "")
    _shot(page, "job_detail")
    # The failed job's page names the class and the reader's message.
    (failed,) = served.job_ids(JobState.FAILED)
    page.goto(f"{served.url}/job/{failed}")
    fields = page.locator("#job-fields").inner_text()
    assert "bad_input" in fields and f"{BROKEN}.pkl" in fields


def _colour_pixels(jpeg: bytes) -> tuple[tuple[int, int], int, int]:
    """(height, width), and the counts of the evidence's detection (cyan) and SMPL
    (magenta) pixels in a decoded JPEG."""
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None, "not a decodable image"
    b, g, r = (img[..., k].astype(int) for k in range(3))
    cyan = int(((b > 200) & (g > 200) & (r < 90)).sum())
    magenta = int(((b > 200) & (g < 90) & (r > 200)).sum())
    return img.shape[:2], cyan, magenta


def test_review_page_lists_the_ground_truth_suspect_first_with_its_evidence(
    page,
    served: Served,  # noqa: ANN001
) -> None:
    recs = served.ledger.jobs(served.job_ids(JobState.SUCCEEDED))
    # The worker's check flagged the displaced walker's video and only it; the intact
    # videos were checked too (a check that passed, not a missing one).
    (suspect,) = [r for r in recs if r.gt_suspect]
    assert suspect.sequence == DISPLACED and suspect.subject == 0
    check = suspect.ground_truth
    assert check is not None and check.suspect and check.reason
    assert check.worst_frames and check.worst_frames[0] in DISPLACED_FRAMES
    intact = [r for r in recs if r.id != suspect.id]
    assert len(intact) >= 3
    for r in intact:
        gt = r.ground_truth
        assert gt is not None and not gt.suspect and gt.evidence_frames >= 5, r.id

    page.goto(f"{served.url}/runs/{RUN}")
    assert page.locator("[data-count=gt-suspect]").inner_text() == "1"
    with page.expect_response(lambda r: "/evidence/" in r.url) as evidence_response:
        page.goto(f"{served.url}/runs/{RUN}/review")
    cards = page.locator(".vcard")
    assert cards.count() == len(recs)
    first = cards.first
    assert first.get_attribute("data-job") == suspect.id
    assert first.get_attribute("data-suspect") == "1"
    assert page.locator(".vcard[data-suspect]").count() == 1
    assert "ground-truth suspect" in first.locator("header").inner_text()
    assert first.locator(".gt-reason").inner_text() == check.reason
    assert page.locator("#gt-suspects").inner_text().startswith("1 ground-truth suspect")
    # Its evidence image: the worst frame, answered as a JPEG, loaded by the browser.
    resp = evidence_response.value
    assert resp.url.endswith(f"/evidence/{suspect.id}.jpg")
    assert resp.status == 200 and resp.headers["content-type"] == "image/jpeg"
    img = first.locator(".gt-evidence img")
    page.wait_for_function("img => img.complete && img.naturalWidth > 0", arg=img.element_handle())
    assert f"frame {check.worst_frames[0]}" in first.locator(".gt-evidence").inner_text()
    # The intact videos have no evidence panel, only the check's summary.
    assert page.locator(".vcard:not([data-suspect]) .gt-evidence").count() == 0
    assert "0/6 over" in page.locator(f'.vcard[data-job="{intact[0].id}"] footer').inner_text()
    _shot(page, "review_suspect")
    # Detections and projected SMPL joints are drawn on it, in their colours.
    data = resp.body()
    assert data[:3] == b"\xff\xd8\xff"
    shape, cyan, magenta = _colour_pixels(data)
    assert shape[0] == 480 and cyan > 30 and magenta > 30, (shape, cyan, magenta)

    # The exclusion dialog suggests the ground-truth reason for a suspect; nothing is
    # excluded until the reviewer confirms (Escape leaves it as it was).
    page.locator("body").click(position={"x": 5, "y": 300})
    assert page.locator(".vcard.cur").get_attribute("data-job") == suspect.id
    page.keyboard.press("x")
    dialog = page.locator("#exclude-dialog")
    dialog.wait_for(state="visible")
    assert dialog.locator("input[name=reason][value=gt_error]").is_checked()
    page.keyboard.press("Escape")
    dialog.wait_for(state="hidden")
    rec = served.ledger.job(suspect.id)
    assert rec is not None and rec.state is JobState.SUCCEEDED and not rec.excluded

    # The route reads only what the ledger names: an intact video's frame on request,
    # nothing for a frame outside the video, an unknown job or a path.
    with httpx.Client(base_url=served.url) as c:
        frame = intact[0].ground_truth.worst_frames[0]  # type: ignore[union-attr]
        r = c.get(f"/evidence/{intact[0].id}.jpg", params={"frame": frame})
        assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
        assert c.get(f"/evidence/{suspect.id}.jpg", params={"frame": 39}).status_code == 404
        assert c.get(f"/evidence/{suspect.id}.jpg", params={"frame": "x"}).status_code == 422
        assert c.get(f"/evidence/{RUN}/train/nobody_s0_f00000.jpg").status_code == 404
    for path in (
        "/evidence/../../etc/passwd.jpg",
        f"/evidence/{RUN}/../../../etc/passwd.jpg",
        f"/evidence/{RUN}/%2e%2e/%2e%2e/etc/passwd.jpg",
    ):
        status, body = _raw_get(served.url, path)
        assert status in (403, 404), (path, status)
        assert b"root:" not in body


def test_evidence_follows_a_frame_composited_at_a_reduced_resolution(served: Served) -> None:
    """Labels are in full-resolution pixels; a frame composited smaller (a reduced
    render resolution) gets the marks at the same places of the picture."""
    from farm.dashboard.evidence import HEIGHT, draw_evidence
    from farm.labels.labels_file import read_labels

    (suspect,) = [r for r in served.ledger.jobs(served.job_ids(JobState.SUCCEEDED)) if r.gt_suspect]
    folder = Path(suspect.output)
    labels = read_labels(folder)
    assert labels is not None and labels.image_size == (180, 320)
    frame = suspect.ground_truth.worst_frames[0]  # type: ignore[union-attr]
    full = cv2.imread(str(folder / f"image_{frame:05d}.jpg"))
    assert full.shape[:2] == (320, 180)
    # A plain grey frame: only the marks are cyan, wherever the blanket's colour is.
    grey = np.full_like(full, 128)
    small = cv2.resize(grey, (90, 160))

    def marks(image: np.ndarray) -> tuple[tuple[int, ...], np.ndarray]:
        drawn = draw_evidence(image, labels, suspect.subject, frame)
        b, g, r = (drawn[..., k].astype(int) for k in range(3))
        ys, xs = np.nonzero((b > 200) & (g > 200) & (r < 90))
        assert len(xs) > 30
        return drawn.shape, np.array([xs.mean(), ys.mean()])

    (shape_full, at_full), (shape_small, at_small) = marks(grey), marks(small)
    assert shape_full[0] == shape_small[0] == HEIGHT
    # The same picture, up to the crop's rounding to whole pixels of the smaller frame
    # (a few pixels at this zoom); points left unscaled land about a hundred pixels off.
    assert abs(shape_full[1] - shape_small[1]) <= 6
    assert np.abs(at_full - at_small).max() < 10, (at_full, at_small)


def test_exclude_from_the_review_page_changes_the_ledger_and_the_export(
    page,
    served: Served,
    tmp_path: Path,  # noqa: ANN001
) -> None:
    page.goto(f"{served.url}/runs/{RUN}/review")
    page.fill("#reviewer", "rita")
    cards = page.locator(".vcard")
    ids = [cards.nth(i).get_attribute("data-job") for i in range(cards.count())]
    assert sorted(ids) == sorted(served.job_ids(JobState.SUCCEEDED))  # type: ignore[type-var]
    # Every finished video with frames shows its contact sheet.
    for job_id in _videos_with_frames(served):
        img = page.locator(f'.vcard[data-job="{job_id}"] .pic img')
        assert "preview.jpg" in (img.get_attribute("src") or "")
    target = _videos_with_frames(served)[0]
    page.locator("body").click(position={"x": 5, "y": 300})  # focus the page, not the input
    for _ in range(ids.index(target)):
        page.keyboard.press("j")
    assert page.locator(".vcard.cur").get_attribute("data-job") == target
    page.keyboard.press("x")
    dialog = page.locator("#exclude-dialog")
    dialog.wait_for(state="visible")
    page.keyboard.press("2")  # gt_error
    page.keyboard.press("n")
    page.keyboard.type("pose flips at frame 1")
    _shot(page, "review_exclude_dialog")
    page.keyboard.press("Enter")
    # The action's answer marks the card excluded, and the live region's next poll
    # drops it from the "to review" view: under load both can come between two checks
    # of the page (CI saw it once), so the ledger is read, then the excluded view.
    rec = wait_for(
        lambda: (r := served.ledger.job(target)) and r.state is JobState.EXCLUDED and r,
        30, f"{target} excluded in the ledger",
    )  # fmt: skip
    assert (rec.exclude_reason, rec.exclude_note, rec.excluded_by) == (
        "gt_error", "pose flips at frame 1", "rita",
    )  # fmt: skip
    assert rec.excluded_at and abs(rec.excluded_at - served.ledger.server_time()) < 120
    # The review moved on to the next video (or none is left to review).
    page.wait_for_function(
        "job => { const c = document.querySelector('.vcard.cur');"
        " return !c || c.dataset.job !== job; }",
        arg=target,
    )  # fmt: skip
    _shot(page, "review")
    page.goto(f"{served.url}/runs/{RUN}/review?show=excluded")
    excl = page.locator(f'.vcard[data-job="{target}"] .excl').text_content() or ""
    assert "gt_error" in excl and "pose flips at frame 1" in excl and "rita" in excl, excl

    # The export (reading the same ledger through the dashboard's server) skips it.
    export = tmp_path / "export"
    res = subprocess.run(
        [*FARM, "export", "--out", str(export), "--farm-out", str(served.out), "--json"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    index = json.loads((export / "export_index.json").read_text())
    exported = set(index["videos"])
    rec_split, video = rec.split, rec.video
    assert f"{rec_split}/{video}" not in exported
    assert not (export / rec_split / rec.sequence / video).exists()
    others = {f"{r.split}/{r.video}" for r in served.ledger.jobs(_videos_with_frames(served))}
    assert others - {f"{rec_split}/{video}"} <= exported and exported
    stats = json.loads((export / "stats.json").read_text())
    assert stats["splits"][rec_split]["excluded"]["videos"] == 1
    assert "gt_error" in stats["splits"][rec_split]["excluded_by_reason"]


def test_include_from_the_review_page(page, served: Served) -> None:  # noqa: ANN001
    (target,) = served.job_ids(JobState.EXCLUDED)
    page.goto(f"{served.url}/runs/{RUN}/review?show=excluded")
    page.fill("#reviewer", "ivan")
    page.locator("body").click(position={"x": 5, "y": 300})
    assert page.locator(".vcard.cur").get_attribute("data-job") == target
    page.keyboard.press("i")
    # As for the exclusion: the card may leave the "excluded" view before a check of
    # the page sees its new state, so the ledger is read, then the "to review" view.
    rec = wait_for(
        lambda: (r := served.ledger.job(target)) and r.state is JobState.SUCCEEDED and r,
        30, f"{target} included again in the ledger",
    )  # fmt: skip
    assert not rec.excluded and rec.raw.get("included_by") == "ivan"
    page.goto(f"{served.url}/runs/{RUN}/review")
    card = page.locator(f'.vcard[data-job="{target}"]')
    assert (
        card.get_attribute("data-state") == "succeeded" and not card.locator(".excl").text_content()
    )


def test_requeue_a_failed_job_from_the_page(page, served: Served) -> None:  # noqa: ANN001
    (failed,) = served.job_ids(JobState.FAILED)
    assert failed not in broker_job_ids(served.ledger.r, served.queue)
    page.goto(f"{served.url}/runs/{RUN}/review?show=failed")
    card = page.locator(f'.vcard[data-job="{failed}"]')
    assert "bad_input" in card.inner_text()
    page.locator("body").click(position={"x": 5, "y": 300})
    page.keyboard.press("r")
    _when_state(page, ".vcard", failed, "queued")
    assert served.ledger.state(failed) is JobState.QUEUED
    assert failed in broker_job_ids(served.ledger.r, served.queue)  # the Celery message

    # A worker picks it up (the ledger calls a worker makes): while it runs, the review
    # page shows the newest rendered frame from its work folder as the thumbnail.
    led = served.ledger
    token = uuid.uuid4().hex
    assert led.claim(failed, "test-worker", token).ok
    rec = led.job(failed)
    assert rec is not None
    run = led.get_run(RUN)
    assert run is not None
    # Where a worker renders this attempt: the same folder the dashboard looks in.
    work = attempt_work_dir(run.output_root, RUN, rec.split, rec.video, rec.attempts, token)
    work.mkdir(parents=True)
    masks = sorted(served.out.glob("*/*/*/masks/*.png"))
    assert masks, "the finished run has masks to borrow a real PNG from"
    for n in (0, 1):
        shutil.copy(masks[0], work / f"render_{n:05d}.png")
    page.goto(f"{served.url}/runs/{RUN}/review?show=running")
    img = page.locator(f'.vcard[data-job="{failed}"] img')
    assert (img.get_attribute("src") or "").endswith("render_00001.png")
    page.wait_for_function("document.querySelector('.vcard img').naturalWidth > 0")
    _shot(page, "review_running")
    # It fails again; re-queue it from the job table, by selection, clearing its history.
    assert led.fail(failed, token, FailureClass.BAD_INPUT, "still not a pickle") is JobState.FAILED
    shutil.rmtree(work)
    page.goto(f"{served.url}/runs/{RUN}/jobs?state=failed")
    page.click("#select-failed")
    assert page.locator("#n-selected").inner_text() == "1"
    page.check("#requeue-clear")
    page.click("#requeue-selected")
    _when_state(page, "tr", failed, "queued")
    rec = led.job(failed)
    assert rec and rec.state is JobState.QUEUED and rec.failure_class is None
    assert rec.content_failures == 0 and len(led.attempts(failed)) == 2


def test_actions_without_the_token_are_refused(browser, served: Served) -> None:  # noqa: ANN001
    target = _videos_with_frames(served)[0]
    body = {"job": target, "reason": "other"}
    before = served.ledger.job(target)
    assert before is not None and before.state is JobState.SUCCEEDED
    with httpx.Client(base_url=served.url) as c:
        assert c.post("/api/exclude", json=body).status_code == 403
        assert (
            c.post("/api/exclude", json=body, headers={"X-Farm-Token": "x" * 30}).status_code == 403
        )
        assert c.post("/api/requeue", json={"jobs": [target]}).status_code == 403
        assert c.post("/api/include", json={"job": target}).status_code == 403
        # A cookie alone is not enough (a forged cross-site form would carry it).
        c.cookies.set("farm_dashboard_token", TOKEN)
        assert c.post("/api/exclude", json=body).status_code == 403
        # Another origin is refused even with the token; GET never changes anything.
        bad_origin = {"X-Farm-Token": TOKEN, "Origin": "http://evil.example"}
        assert c.post("/api/exclude", json=body, headers=bad_origin).status_code == 403
        assert c.get("/api/exclude").status_code == 405
        assert c.get("/login", params={"token": "wrong" * 5}).status_code == 403
    # A browser that never logged in gets read-only pages, and its fetches are refused.
    ctx = browser.new_context()
    pg = ctx.new_page()
    pg.goto(f"{served.url}/runs/{RUN}/review")
    assert pg.locator('meta[name="farm-token"]').count() == 0
    assert pg.locator("[data-action=exclude]").count() == 0
    status = pg.evaluate(
        """async (body) => (await fetch('/api/exclude', {method: 'POST',
             headers: {'Content-Type': 'application/json'}, body: JSON.stringify(body)})).status""",
        body,
    )
    assert status == 403
    ctx.close()
    after = served.ledger.job(target)
    assert after is not None and after.state is JobState.SUCCEEDED and not after.excluded


def _raw_get(url: str, path: str) -> tuple[int, bytes]:
    """A GET with the path sent exactly as given (HTTP clients normalise ``..``)."""
    host, port = url.removeprefix("http://").split(":")
    conn = http.client.HTTPConnection(host, int(port), timeout=10)
    try:
        conn.putrequest("GET", path, skip_accept_encoding=True)
        conn.endheaders()
        resp = conn.getresponse()
        return resp.status, resp.read()
    finally:
        conn.close()


def test_paths_outside_the_output_root_are_refused(served: Served, tmp_path: Path) -> None:
    job_id = _videos_with_frames(served)[0]
    rec = served.ledger.job(job_id)
    assert rec is not None
    rel = Path(rec.output).relative_to(served.out).as_posix()
    status, data = _raw_get(served.url, f"/files/{RUN}/{rel}/preview.jpg")
    assert status == 200 and data[:3] == b"\xff\xd8\xff"  # a JPEG from inside the root
    # Outside secrets to reach for, and links to them planted inside the root.
    secret = tmp_path / "secret.jpg"
    secret.write_bytes(b"\xff\xd8\xff secret")
    (served.out / "escape.jpg").symlink_to(secret)
    (served.out / "escape_dir").symlink_to(tmp_path, target_is_directory=True)
    (served.out / "passwd.txt").symlink_to("/etc/passwd")
    refused = [
        "/files/../../etc/passwd",
        f"/files/{RUN}/../../etc/passwd",
        f"/files/{RUN}/%2e%2e/%2e%2e/etc/passwd",
        f"/files/{RUN}/{rel}/../../../../../../etc/passwd",
        f"/files/{RUN}//etc/passwd",
        f"/files/{RUN}/%2Fetc%2Fpasswd",
        f"/files/{RUN}/escape.jpg",
        f"/files/{RUN}/escape_dir/secret.jpg",
        f"/files/{RUN}/passwd.txt",
        f"/files/{RUN}/.farm/redis.json",
        f"/files/{RUN}/.farm/redis/appendonly.aof",
        f"/files/{RUN}/{rel}/meta.json%00.jpg",
    ]
    for path in refused:
        status, data = _raw_get(served.url, path)
        assert status == 403, (path, status, data[:200])
        assert b"secret" not in data and b"root:" not in data
    # The Blender logs are served (as text), from inside the root.
    log = sorted((served.out / ".farm" / "logs").rglob("*.log"))[0]
    status, data = _raw_get(served.url, f"/files/{RUN}/{log.relative_to(served.out).as_posix()}")
    assert status == 200 and b"BLANKETGEN_PROGRESS" in data


def test_links_planted_inside_the_root_to_the_farms_own_files_are_refused(
    served: Served,
) -> None:
    """The served-file rules hold for a link's target too: a ``*.json`` or ``*.txt``
    link inside a video folder to the embedded Redis's files is refused (it once served
    the append-only file, i.e. the whole ledger, and the password in redis.json)."""
    job_id = _videos_with_frames(served)[0]
    rec = served.ledger.job(job_id)
    assert rec is not None
    video = Path(rec.output)
    farm_dir = served.out / ".farm"
    targets = [farm_dir / "redis.json", *sorted(p for p in farm_dir.rglob("*") if p.is_file()
               and "redis" in p.relative_to(farm_dir).parts[0])]  # fmt: skip
    assert len(targets) >= 3, targets  # redis.json, redis.conf, the append-only file(s)
    planted = []
    for i, target in enumerate(targets):
        link = video / f"planted_{i}.json"
        link.symlink_to(target)
        planted.append(link)
    loop = video / "loop.json"
    loop.symlink_to(loop)
    try:
        rel = video.relative_to(served.out).as_posix()
        for link in planted:
            status, data = _raw_get(served.url, f"/files/{RUN}/{rel}/{link.name}")
            assert status == 403, (link, link.resolve(), status, data[:200])
            assert b"password" not in data and b"appendonly" not in data
        # A name the filesystem cannot look up is not there; never a server error.
        assert _raw_get(served.url, f"/files/{RUN}/{rel}/loop.json")[0] == 404
        assert _raw_get(served.url, f"/files/{RUN}/{rel}/{'x' * 5000}.json")[0] == 404
        assert _raw_get(served.url, f"/files/{RUN}/{'d' * 300}/{'x' * 300}.json")[0] == 404
        # A link to an allowed file inside the root is still served.
        good = video / "same_preview.jpg"
        good.symlink_to(video / "preview.jpg")
        planted.append(good)
        assert _raw_get(served.url, f"/files/{RUN}/{rel}/same_preview.jpg")[0] == 200
    finally:
        for link in [*planted, loop]:
            link.unlink()


def test_only_the_hosts_the_dashboard_serves_are_answered(served: Served) -> None:
    """DNS rebinding: a page of evil.example re-pointed at 127.0.0.1 sends its own name
    as Host; every route refuses it (421) before reading anything."""
    port = served.url.rsplit(":", 1)[1]
    with httpx.Client(base_url=served.url) as c:
        for path in ("/", f"/runs/{RUN}/jobs", "/metrics", f"/api/runs/{RUN}/overview"):
            r = c.get(path, headers={"Host": f"evil.example:{port}"})
            assert r.status_code == 421, (path, r.status_code, r.text[:200])
            assert "evil.example" in r.text and "farm" not in r.text.split("host")[0].lower()
        for host in (f"localhost:{port}", f"127.0.0.1:{port}", "LOCALHOST", f"[::1]:{port}"):
            assert c.get("/", headers={"Host": host}).status_code in (200, 303), host
        assert c.get("/", headers={"Host": ""}).status_code in (400, 421)
        post = c.post("/api/include", json={"job": "x"},
                      headers={"Host": "evil.example", "X-Farm-Token": TOKEN})  # fmt: skip
        assert post.status_code == 421


def test_a_cross_site_post_without_an_origin_is_refused(served: Served) -> None:
    """With the token, a browser's cross-site POST is still refused when it says so by
    Sec-Fetch-Site or by a foreign Referer (no Origin header); a same-site one is judged
    by the token alone."""
    target = _videos_with_frames(served)[0]
    body = {"job": target, "reason": "other"}
    with httpx.Client(base_url=served.url) as c:
        for headers in (
            {"Sec-Fetch-Site": "cross-site"},
            {"Sec-Fetch-Site": "same-site"},
            {"Referer": "http://evil.example/page"},
            {"Origin": "null"},
        ):
            r = c.post("/api/exclude", json=body, headers={"X-Farm-Token": TOKEN, **headers})
            assert r.status_code == 403 and "cross-origin" in r.text, (headers, r.text)
        own = {"X-Farm-Token": TOKEN, "Sec-Fetch-Site": "same-origin",
               "Referer": f"{served.url}/runs/{RUN}/review"}  # fmt: skip
        r = c.post("/api/include", json={"job": target}, headers=own)
        assert r.status_code != 403, r.text  # reaches the action (not excluded: 409 or 200)
    after = served.ledger.job(target)
    assert after is not None and not after.excluded


def test_job_table_filters(page, served: Served) -> None:  # noqa: ANN001
    page.goto(f"{served.url}/runs/{RUN}/jobs")
    total = sum(served.ledger.counts(RUN).values())
    assert page.locator("#matched").inner_text() == str(total)
    page.select_option("select[name=sequence]", f"validation/{BROKEN}")
    page.click("button[type=submit]")
    assert page.locator("#jobs tbody tr.nav-item").count() == 1
    page.goto(f"{served.url}/runs/{RUN}/jobs?subject=1")
    subj1 = [r for r in served.ledger.jobs(served.job_ids(JobState.SUCCEEDED)) if r.subject == 1]
    assert page.locator("#matched").inner_text() == str(len(subj1))
    page.goto(f"{served.url}/runs/{RUN}/jobs?state=succeeded&failure_class=render")
    assert page.locator("#matched").inner_text() == "0"
    # j/k move through the rows; Enter opens the job.
    page.goto(f"{served.url}/runs/{RUN}/jobs?state=succeeded")
    page.locator("body").click(position={"x": 5, "y": 5})
    page.keyboard.press("j")
    second = page.locator("tr.nav-item.cur").get_attribute("data-job")
    page.keyboard.press("Enter")
    page.wait_for_url(f"**/job/{second}")
    # The workers page lists the local worker that did the jobs (stopped by now).
    page.goto(f"{served.url}/workers")
    assert page.locator("#workers").is_visible()


def test_workers_page_shows_device_current_job_and_heartbeat(page, served: Served) -> None:  # noqa: ANN001
    job_id = _videos_with_frames(served)[0]
    name = "gpu-node-3-cuda1"
    served.ledger.register_worker(name, {"host": "gpu-node-3", "device": "cuda", "gpu": 1})
    served.ledger.set_worker_job(name, job_id)
    try:
        page.goto(f"{served.url}/workers")
        row = page.locator(f'#workers tr[data-worker="{name}"]')
        cells = [row.locator("td").nth(i).inner_text() for i in range(8)]
        assert cells[:4] == [name, "gpu-node-3", "cuda", "1"]
        assert cells[4] == job_id and cells[6] == "alive"
        assert cells[5].endswith(" s ago")
        _shot(page, "workers")
        row.locator("a").click()
        page.wait_for_url(f"**/job/{job_id}")
    finally:
        served.ledger.unregister_worker(name)


def test_workers_page_shows_paused_and_quarantined_workers_with_the_reason(
    page,
    served: Served,  # noqa: ANN001
) -> None:
    """The states a worker sets in the registry when it stops claiming (a full disk, a sick GPU)."""
    paused, sick = "full-disk-node", "sick-gpu-node"
    served.ledger.register_worker(paused, {"host": "a", "device": "cpu"})
    served.ledger.register_worker(sick, {"host": "b", "device": "optix", "gpu": 0})
    served.ledger.set_worker_fields(paused, state="paused", state_reason="only 0.2 MiB free on /x")
    served.ledger.set_worker_fields(
        sick, state="quarantined", state_reason="3 device failures in a row; last: OPTIX"
    )
    try:
        page.goto(f"{served.url}/workers")
        for name, state, reason in (
            (paused, "paused", "only 0.2 MiB free on /x"),
            (sick, "quarantined", "3 device failures in a row"),
        ):
            cell = page.locator(f'#workers tr[data-worker="{name}"] td.worker-state')
            assert cell.get_attribute("data-state") == state
            assert state in cell.inner_text() and reason in cell.inner_text()
    finally:
        served.ledger.unregister_worker(paused)
        served.ledger.unregister_worker(sick)


def test_the_dashboard_outlives_the_local_run_it_watched(tmp_path: Path) -> None:
    """Opened on a live local run, the dashboard keeps working when the run ends and
    its Redis stops: it then serves the run's data itself (and says so in redis.json)."""
    from farm.broker.embedded_redis import EmbeddedRedis
    from farm.scheduler.plan import RunSettings, make_job

    out = tmp_path / "out"
    info_path = out / ".farm" / "redis.json"
    srv = EmbeddedRedis(out / ".farm" / "redis").start()
    # Stands for the `farm run` process that owns the live server.
    owner = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    dash = None
    try:
        srv.write_info(info_path, owner_pid=owner.pid, run="live")
        led = Ledger(srv.client(), FarmSettings())
        run = RunSettings(
            name="live", dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=out
        )
        led.create_run(run)
        jobs = [make_job(run, "train", "seqA", 0, s, s + 10, 100) for s in (0, 48)]
        led.add_jobs(jobs, enqueue=True)
        tok = uuid.uuid4().hex
        assert led.claim(jobs[0].job_id, "w", tok).ok
        assert led.complete(jobs[0].job_id, tok, {"frames_done": 10})[0]
        led.r.close()

        port = free_port()
        env = {k: v for k, v in os.environ.items() if k != "FARM_REDIS_URL"}
        dash = subprocess.Popen(
            [*FARM, "dashboard", "--farm-out", str(out), "--port", str(port), "--token", TOKEN],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
        )  # fmt: skip
        url = f"http://127.0.0.1:{port}"

        def overview() -> dict | None:
            try:
                r = httpx.get(f"{url}/api/runs/live/overview", timeout=5)
            except httpx.HTTPError:
                return None
            return r.json() if r.status_code == 200 else None

        st = wait_for(overview, 60, "the dashboard on the live run")
        assert st["by_state"]["succeeded"] == 1 and st["by_state"]["queued"] == 1  # type: ignore[index]
        assert json.loads(info_path.read_text())["owner_pid"] == owner.pid  # still the run's
        # The run ends the way run_local ends: server shut down, process gone, file removed.
        srv.close()
        owner.kill()
        owner.wait()
        info_path.unlink()
        page = wait_for(
            lambda: (
                (r := httpx.get(f"{url}/runs/live", follow_redirects=True, timeout=30))
                and r.status_code == 200
                and r
            ),
            60,
            "the dashboard to serve the ended run",
        )
        assert "succeeded" in page.text  # type: ignore[union-attr]
        info = json.loads(info_path.read_text())
        assert info["owner_pid"] == dash.pid and info["held_by"] == "farm dashboard"
        r = httpx.post(
            f"{url}/api/exclude",
            json={"job": jobs[0].job_id, "reason": "other", "who": "late reviewer"},
            headers={"X-Farm-Token": TOKEN},
            timeout=30,
        )
        assert r.status_code == 200, r.text
        led = Ledger(parse_redis_url(info["url"]).client(), FarmSettings())
        rec = led.job(jobs[0].job_id)
        assert rec and rec.state is JobState.EXCLUDED and rec.excluded_by == "late reviewer"
        led.r.close()
    finally:
        if dash is not None:
            dash.terminate()
            dash.wait(timeout=60)
        owner.kill()
        owner.wait()
        srv.close()
    assert not info_path.exists()  # the dashboard stopped its server and cleaned up
