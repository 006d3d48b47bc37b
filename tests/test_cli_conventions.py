"""The conventions every ``farm`` command keeps (one consistent CLI).

- every option and argument of every command has help text (a walk over the click
  command tree, so a new option without help fails here);
- one name and one help text per concept (``--blanket``, ``--farm-out``, ``--redis``;
  ``farm job`` has no ``--preset``);
- options that take one of a fixed set list the set from the code's own tables, and
  any other value is a usage error (exit 2) naming the allowed values;
- tables keep whole headers and whole names at 80 columns, a name never folded onto
  two lines, and on one line in a pipe (a real redis-server holds a ledger with a long
  job name);
- the progress display of ``farm run`` and ``farm export``: a bar with the count and
  an ETA on a terminal, plain lines otherwise;
- exit statuses from one enum: usage errors 2, state conflicts 3, documented in
  ``farm --help`` and README.md, and no bare numbers in ``farm/cli``.
"""

from __future__ import annotations

import io
import re
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import redis
import typer.main
from typer.testing import CliRunner

from farm.cli import app
from farm.cli.console import PIPE_WIDTH, FarmConsole
from farm.cli.exit_codes import EXIT_CODES_HELP, ExitCode, exit_code_for
from farm.cli.options import FarmOutOpt, RedisOpt
from farm.cli.progress import CountProgress, run_progress
from farm.cli.run_options import JOB_OPTIONS, RunOptions, with_run_options
from farm.contract import BLANKET_PRESETS, RENDER_PROFILES, SPLITS, RenderDevice
from farm.scheduler.ledger import JobState, Ledger, LedgerError, RunSummary
from farm.scheduler.plan import RunSettings, make_job
from farm.settings import FarmSettings

ROOT = Path(__file__).resolve().parents[1]


def _commands() -> Iterator[tuple[str, Any]]:
    """Every command of ``farm`` (through any nesting of groups), by its path."""
    root = typer.main.get_command(app)

    def walk(cmd: Any, path: str) -> Iterator[tuple[str, Any]]:
        if callable(getattr(cmd, "list_commands", None)):
            ctx = cmd.context_class(cmd)
            for name in cmd.list_commands(ctx):
                yield from walk(cmd.get_command(ctx, name), f"{path} {name}".strip())
        else:
            yield path, cmd

    yield from walk(root, "")


def _help_of(annotation: Any) -> str:
    """The help text of an ``Annotated[..., typer.Option(...)]``."""
    return next(m.help for m in annotation.__metadata__ if hasattr(m, "help"))


def _invoke(*args: str, columns: int = 400) -> Any:
    return CliRunner().invoke(app, list(args), env={"COLUMNS": str(columns)})


# -- help text ----------------------------------------------------------------------------


def test_every_option_and_argument_of_every_command_has_help() -> None:
    missing = set()
    for path, cmd in _commands():
        assert (cmd.help or "").strip(), f"farm {path} has no docstring"
        for param in cmd.params:
            if not (getattr(param, "help", None) or "").strip():
                missing.add((path, param.name))
    assert not missing, f"without help: {sorted(missing)}"


# -- one name per concept -----------------------------------------------------------------


def _params(flag: str) -> list[tuple[str, Any]]:
    return [(path, p) for path, cmd in _commands() for p in cmd.params if flag in p.opts]


def test_the_blanket_preset_is_blanket_everywhere_and_there_is_no_preset() -> None:
    blanket = {path for path, _ in _params("--blanket")}
    assert {"run", "submit", "job"} <= blanket
    assert _params("--preset") == []
    res = _invoke("job", "--help")
    assert res.exit_code == 0 and "--blanket" in res.output and "--preset" not in res.output


def test_farm_out_and_redis_mean_one_thing_with_one_help_text() -> None:
    farm_out = _params("--farm-out")
    assert {path for path, _ in farm_out} >= {
        "status", "requeue", "exclude", "include", "cancel", "pause", "resume", "logs",
        "dashboard", "export",
    }  # fmt: skip
    assert {p.help for _, p in farm_out} == {_help_of(FarmOutOpt)}
    optional = [(path, p) for path, p in _params("--redis") if path not in ("submit", "worker")]
    assert len(optional) >= 10 and {p.help for _, p in optional} == {_help_of(RedisOpt)}


def test_export_takes_an_object_store_as_output_root_not_as_farm_out(tmp_path: Path) -> None:
    res = _invoke(
        "export", "--out", str(tmp_path / "x"), "--farm-out", "s3://bucket/prefix", "--no-ledger"
    )
    assert res.exit_code == ExitCode.USAGE, res.output
    assert "--output-root" in res.output


# -- choices ------------------------------------------------------------------------------

#: (command line before the choice, flag, the allowed values from the code's tables)
CHOICES = [
    (["run", "/d", "--smpl", "/m", "--out", "/o"], "--profile", list(RENDER_PROFILES)),
    (["submit", "/d", "--smpl", "/m", "--out", "/o"], "--blanket", list(BLANKET_PRESETS)),
    (
        ["job", "/d", "--smpl", "/m", "--sequence", "s", "--out", "/o"],
        "--blanket",
        list(BLANKET_PRESETS),
    ),  # fmt: skip
    (
        ["job", "/d", "--smpl", "/m", "--sequence", "s", "--out", "/o"],
        "--device",
        [d.value for d in RenderDevice],
    ),  # fmt: skip
    (["run", "/d", "--smpl", "/m", "--out", "/o"], "--device", [d.value for d in RenderDevice]),
    (["run", "/d", "--smpl", "/m", "--out", "/o"], "--split", list(SPLITS)),
    (["requeue"], "--split", list(SPLITS)),
    (["exclude", "v"], "--reason", ["cloth_failure", "gt_error", "other"]),
    (["eval", "p.json", "--gt", "/g"], "--split", list(SPLITS)),
]


@pytest.mark.parametrize(("args", "flag", "allowed"), CHOICES, ids=lambda v: str(v)[:40])
def test_a_value_outside_a_choice_is_a_usage_error_naming_the_choices(
    args: list[str], flag: str, allowed: list[str]
) -> None:
    res = _invoke(*args, flag, "no_such_value")
    assert res.exit_code == ExitCode.USAGE, res.output
    text = " ".join(res.output.split())
    assert flag in text and "no_such_value" in text
    for value in allowed:
        assert f"'{value}'" in text, (value, text)
    helped = _invoke(args[0], "--help")
    assert "|".join(allowed) in helped.output, helped.output


def test_the_old_preset_spelling_is_a_usage_error_naming_it(tmp_path: Path) -> None:
    seen: list[RunOptions] = []
    capture = typer.Typer()

    @capture.command()
    @with_run_options(JOB_OPTIONS)
    def main(*, opts: RunOptions) -> None:
        """Records its options."""
        seen.append(opts)

    res = CliRunner().invoke(capture, ["--preset", "full_body"])
    assert res.exit_code == ExitCode.USAGE and not seen
    assert "No such option: --preset" in res.output, res.output
    res = CliRunner().invoke(capture, ["--blanket", "full_body"])
    assert res.exit_code == 0 and seen[-1].blanket == "full_body", res.output


# -- exit codes ---------------------------------------------------------------------------


def test_exit_codes_are_documented_in_the_help_and_the_readme() -> None:
    res = _invoke("--help", columns=400)
    text = " ".join(res.output.split())
    assert " ".join(EXIT_CODES_HELP.split()) in text
    readme = (ROOT / "README.md").read_text()
    section = readme[readme.index("### Exit codes") :].split("\n## ", 1)[0]
    for code in ExitCode:
        assert re.search(rf"^\| {code.value} \| ", section, re.M), code
    assert (ExitCode.USAGE, ExitCode.CONFLICT) == (2, 3)


def test_no_bare_exit_status_in_the_commands() -> None:
    """Statuses are ExitCode members (click's own usage errors are 2 as well)."""
    bare = re.compile(r"(typer\.Exit|SystemExit|sys\.exit)\(\s*\d")
    hits = [
        f"{path.name}:{n}: {line.strip()}"
        for path in sorted((ROOT / "farm" / "cli").glob("*.py"))
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if bare.search(line)
    ]
    assert hits == []


def test_ledger_refusals_are_conflicts_other_errors_usage() -> None:
    assert exit_code_for(LedgerError("job x is succeeded")) is ExitCode.CONFLICT
    assert exit_code_for(LookupError("no video")) is ExitCode.USAGE
    assert exit_code_for(ValueError("bad")) is ExitCode.USAGE


def test_an_unknown_option_is_a_usage_error() -> None:
    res = _invoke("status", "--no-such-option")
    assert res.exit_code == ExitCode.USAGE == 2


def test_usage_errors_and_farm_errors_print_in_one_style(tmp_path: Path) -> None:
    """``error: ...`` on stderr, no box; a usage error adds its usage line."""
    usage = _invoke("status", "--no-such-option", columns=80)
    bad_value = _invoke("status", "--interval", "0", columns=80)
    farm = _invoke("status", "--farm-out", str(tmp_path / "nothing"), columns=80)
    # The run commands' own errors too (a dataset root that is not there).
    missing = str(tmp_path / "no-3dpw")
    run = _invoke("run", missing, "--smpl", missing, "--out", str(tmp_path / "o1"), columns=80)
    submit = _invoke("submit", missing, "--smpl", missing, "--out", str(tmp_path / "o2"),
                     "--redis", "redis://127.0.0.1:1/0", columns=80)  # fmt: skip
    for res in (run, submit):
        assert res.exit_code == ExitCode.USAGE, res.output
        assert res.stderr.startswith("error: DATASET_ROOT") and not res.stdout, res.output
    for res in (usage, bad_value, farm):
        assert res.exit_code == ExitCode.USAGE, res.output
        assert res.stderr.startswith("error: "), res.stderr
        assert not set("╭╮╰╯│─") & set(res.stderr), res.stderr
    assert usage.stderr.splitlines()[:2] == [
        "error: No such option: --no-such-option",
        "Usage: farm status [OPTIONS]",
    ], usage.stderr
    assert "--interval" in bad_value.stderr and "Usage: farm status" in bad_value.stderr
    assert "no local run" in farm.stderr and "Usage:" not in farm.stderr


# -- against a real ledger: conflicts and whole names -------------------------------------

RUN = "conv"
#: Longer than an 80-column table leaves for it (the sequence name pattern allows 128).
LONG_SEQ = "a_very_long_sequence_name_that_goes_on_and_on_past_eighty_columns_00"
LONG_WORKER = "gpu-worker-with-a-rather-long-name-on-node-0042.cluster.example.org"


class _Ledger:
    """A run with a succeeded job of a long name, a running one and a queued one."""

    def __init__(self, client: redis.Redis, out: Path):
        self.led = Ledger(client, FarmSettings())
        run = RunSettings(name=RUN, dataset_root=Path("/d"), smpl_dir=Path("/m"), output_root=out)
        self.led.create_run(run)
        jobs = {
            "done": make_job(run, "train", LONG_SEQ, 0, 0, 40, 40),
            "running": make_job(run, "train", LONG_SEQ, 1, 0, 40, 40),
            "queued": make_job(run, "validation", "short_00", 0, 0, 40, 40),
        }
        self.ids = {k: j.job_id for k, j in jobs.items()}
        self.led.add_jobs(jobs.values(), enqueue=True)
        token = uuid.uuid4().hex
        assert self.led.claim(self.ids["done"], LONG_WORKER, token).ok
        assert self.led.complete(self.ids["done"], token, {"frames_done": 40})[0]
        assert self.led.claim(self.ids["running"], LONG_WORKER, uuid.uuid4().hex).ok
        self.led.register_worker(LONG_WORKER, {"host": "node-0042", "device": "cuda", "gpu": 0})
        self.led.set_worker_job(LONG_WORKER, self.ids["running"])


@pytest.fixture()
def ledger(server: Any, tmp_path: Path) -> Iterator[_Ledger]:
    client = server.client()
    client.flushall()
    yield _Ledger(client, tmp_path / "out")
    client.close()


def _farm(server: Any, *args: str, columns: int = 80) -> Any:
    return _invoke(*args, "--redis", server.url, columns=columns)


@pytest.mark.redis
def test_state_conflicts_exit_with_the_conflict_code(server: Any, ledger: _Ledger) -> None:
    done, queued = ledger.ids["done"], ledger.ids["queued"]
    res = _farm(server, "cancel", done)
    assert res.exit_code == ExitCode.CONFLICT, res.output
    assert "succeeded" in res.stderr
    res = _farm(server, "include", done)
    assert res.exit_code == ExitCode.CONFLICT and "is not excluded" in res.stderr
    res = _farm(server, "requeue", done)
    assert res.exit_code == ExitCode.CONFLICT and "skipped" in res.stdout
    res = _farm(server, "resume", "--run", RUN)
    assert res.exit_code == ExitCode.CONFLICT and "not paused" in res.stderr
    assert ledger.led.state(done) is JobState.SUCCEEDED  # nothing moved
    # The same commands where the state allows them; a job that is not there is usage.
    assert _farm(server, "pause", "--run", RUN).exit_code == ExitCode.OK
    assert _farm(server, "resume", "--run", RUN).exit_code == ExitCode.OK
    assert _farm(server, "cancel", queued).exit_code == ExitCode.OK
    assert _farm(server, "requeue", queued).exit_code == ExitCode.OK
    res = _farm(server, "cancel", "nosuch_s0_f00000")
    assert res.exit_code == ExitCode.USAGE and "no video" in res.stderr


@pytest.mark.redis
def test_piped_tables_keep_whole_names_on_one_line_at_80_columns(
    server: Any, ledger: _Ledger
) -> None:
    res = _farm(server, "status", columns=80)
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    for name in (f"train/{LONG_SEQ}", LONG_WORKER, ledger.ids["running"]):
        assert any(name in line for line in lines), (name, res.stdout)
    assert "…" not in res.stdout
    res = _farm(server, "logs", ledger.ids["done"], columns=80)
    assert res.exit_code == 0, res.output
    assert any(LONG_WORKER in line for line in res.stdout.splitlines()), res.stdout


def _render(renderable: Any, width: int) -> str:
    buf = io.StringIO()
    FarmConsole(file=buf, force_terminal=True, width=width, color_system=None).print(renderable)
    return buf.getvalue()


def _header_cells(text: str) -> list[str]:
    """The header cells of every box table in ``text`` (the lines between ┏ and ┡)."""
    cells: list[str] = []
    inside = False
    for line in text.splitlines():
        if line.startswith("┏"):
            inside = True
        elif line.startswith("┡"):
            inside = False
        elif inside:
            cells += [c.strip() for c in line.strip("┃ ").split("┃")]
    return cells


@pytest.mark.redis
@pytest.mark.parametrize("width", [80, 120])
def test_tables_at_80_and_120_columns_keep_whole_headers_and_names(
    ledger: _Ledger, width: int
) -> None:
    from farm.cli.operator_status import STATE_SHORT, _progress, status_renderable
    from farm.cli.operator_workers import _table
    from farm.local.run import summary_table
    from farm.operator.tracker import RunTracker
    from farm.operator.views import overview
    from farm.operator.workers import worker_statuses

    ov = overview(RunTracker(ledger.led, RUN))
    names = (f"train/{LONG_SEQ}", LONG_WORKER, ledger.ids["running"])
    views = {
        "status": (status_renderable(ov), names),
        "watch": (_progress(ov, width), (f"run {RUN}", "train", "validation")),
        "workers": (_table(worker_statuses(ledger.led)), names[1:]),
        "run": (summary_table(ledger.led.summary(RUN)), names[:1]),
    }
    for view, (renderable, whole) in views.items():
        text = _render(renderable, width)
        lines = text.splitlines()
        assert max(len(line) for line in lines) <= width, (view, text)
        assert "…" not in text, (view, text)
        for line in lines:  # no table cut at the right edge
            assert line[:1] not in "┏┃┡│├└" or line.rstrip()[-1] in "┓┃┩│┤┘", (view, text)
        for name in whole:  # on one line, never folded onto two
            if len(name) <= width - 4:
                assert any(name in line for line in lines), (view, name, text)
            else:  # longer than the width: whole on the lines of its own reference
                assert name in "".join(lines), (view, name, text)
        for head in _header_cells(text):
            assert head and " " not in head.strip() or head in {"gt suspect", "current job",
                "jobs done"}, (view, head)  # fmt: skip
        if view == "watch" and width < 120:
            assert f"{STATE_SHORT['queued']} 1" in text and "queu" not in text, text
    # At 80 columns the short headers are explained once, under their table.
    text = _render(status_renderable(ov), 80)
    assert "q queued" in text and "ok succeeded" in text, text


def test_a_console_off_a_terminal_is_wide_whatever_columns_says(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("COLUMNS", "80")
    piped = FarmConsole(file=io.StringIO())
    assert piped.width == PIPE_WIDTH
    assert FarmConsole(file=io.StringIO(), force_terminal=True).width == 80
    assert FarmConsole(file=io.StringIO(), width=60).width == 60


# -- progress -----------------------------------------------------------------------------


class _Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_the_bar_on_a_terminal_shows_the_count_and_an_eta() -> None:
    buf = io.StringIO()
    console = FarmConsole(file=buf, force_terminal=True, width=120, color_system=None)
    clock = _Clock()
    with CountProgress(console, "run main", "jobs", get_time=clock) as bar:
        for t, done in ((0, 0), (10, 1), (30, 3)):
            clock.now = t
            bar.update(done, 10, info="running 2")
    shown = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", buf.getvalue())  # no cursor moves
    text = [line for line in shown.splitlines() if "run main" in line][-1]
    # 3 done in the 30 s since the start: 0.1 jobs/s, the 7 left in 70 s.
    assert "run main" in text and "3/10" in text and "jobs" in text, text
    assert "ETA 0:01:10" in text and "0:00:30" in text and "running 2" in text, text


def test_off_a_terminal_the_progress_is_plain_lines_when_the_count_changes() -> None:
    buf = io.StringIO()
    clock = _Clock()
    with CountProgress(FarmConsole(file=buf), "export", "videos", get_time=clock) as bar:
        for done in (0, 1, 1, 3):
            bar.update(done, 10)
    assert buf.getvalue().splitlines() == ["0/10 videos", "1/10 videos", "3/10 videos"]
    # At most one line every line_every_s (a long export in a log).
    buf = io.StringIO()
    with CountProgress(
        FarmConsole(file=buf), "export", "videos", line_every_s=10, get_time=clock
    ) as bar:
        for t, done in ((1, 1), (5, 2), (11, 3), (12, 4), (25, 5)):
            clock.now = t
            bar.update(done, 10, line=f"export: {done}/10 videos built")
    assert buf.getvalue().splitlines() == ["export: 3/10 videos built", "export: 5/10 videos built"]


def test_farm_runs_progress_line_off_a_terminal_is_as_it_was() -> None:
    summary = RunSummary(
        run="main",
        total=10,
        by_state={"planned": 0, "queued": 5, "running": 2, "succeeded": 3},
        by_split={},
        by_sequence={},
    )
    out = io.StringIO()
    with run_progress(FarmConsole(file=io.StringIO()), FarmConsole(file=out)) as hook:
        hook(summary, [])
        hook(summary, [])
    assert out.getvalue() == "3/10 done queued=5 running=2 succeeded=3\n"


def test_the_export_builder_counts_videos_once_each_as_they_are_built() -> None:
    from farm.export.builder import Built, _Counter

    calls: list[tuple[int, int]] = []
    counter = _Counter(lambda done, total: calls.append((done, total)), 3)
    first = list(counter.counted([Built("a"), Built("b", needs_bodies=True), Built("c")]))
    assert [b.key for b in first] == ["a", "b", "c"]  # handed back, counted when built
    list(counter.counted([Built("b")]))
    assert calls == [(0, 3), (1, 3), (2, 3), (3, 3)]
