"""``farm status``: a run's jobs by state per split and sequence, frames, throughput,
ETA, workers and recent failures, once or live (``--watch``), as Rich tables or JSON.

The numbers are :func:`farm.operator.views.overview`'s; this module only draws them.
Tables fit their width with whole names and headers (:mod:`farm.util.tables`).
"""

from __future__ import annotations

import time
from typing import Annotated, Any

import typer
from rich.console import Group
from rich.live import Live
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn
from rich.table import Column
from rich.text import Text

from farm.cli.operator_common import (
    STATE_STYLE,
    console,
    first_line,
    open_ledger,
    print_json,
    when,
)
from farm.cli.options import FarmOutOpt, JsonOpt, RedisOpt, RunOpt
from farm.operator.tracker import RunTracker
from farm.operator.views import GroupProgress, RunOverview, format_duration, overview, pick_run
from farm.scheduler.ledger import JobState
from farm.util.tables import Col, FitTable

#: The state columns' short headers, as in ``farm run``'s table.
STATE_SHORT = {
    "planned": "plan",
    "queued": "q",
    "running": "run",
    "succeeded": "ok",
    "failed": "fail",
    "excluded": "excl",
}


def _state_cells(jobs: dict[str, int]) -> list[Text]:
    return [Text(str(jobs.get(s.value, 0) or ""), style=STATE_STYLE[s.value]) for s in JobState]


def _group_table(title: str, groups: list[GroupProgress], label: str) -> FitTable:
    cols = [
        Col(label, kind="name"),
        Col("done"),
        *(Col(s.value, STATE_SHORT[s.value], style=STATE_STYLE[s.value]) for s in JobState),
        Col("frames"),
        Col("gt suspect", "gt?", style="bold red"),
    ]
    rows = [
        [
            g.name,
            f"{g.finished}/{g.total}",
            *_state_cells(g.jobs),
            f"{g.frames_done}/{g.frames_expected}",
            str(g.gt_suspect or ""),
        ]
        for g in groups
    ]
    return FitTable(title, cols, rows)


def _headline(ov: RunOverview) -> Text:
    states = "  ".join(
        f"{s.value} {ov.by_state.get(s.value, 0)}" for s in JobState if ov.by_state.get(s.value)
    )
    tp = ov.throughput
    rate = (
        f"{tp.frames_per_min:.1f} frames/min, {tp.jobs_per_hour:.1f} jobs/h"
        f" over the last {format_duration(tp.window_s)}"
        if tp.frames_per_min and tp.jobs_per_hour
        else "no job finished recently"
    )
    if ov.done:
        eta = "done"
    elif ov.paused_by is not None:
        eta = f"paused by {ov.paused_by} at {when(ov.paused_at)} (farm resume)"
    elif ov.nobody_working:
        eta = "no live worker: queued jobs wait until one is started (farm worker / farm run)"
    elif any(a.stalled for a in ov.alerts):
        eta = "stalled: see the alerts above"
    else:
        eta = f"ETA {format_duration(ov.eta_s)} (at least)"
    text = Text()
    text.append(f"run {ov.run}", style="bold")
    text.append(f": {ov.total} jobs  {states}  priority {ov.priority}\n")
    text.append(f"frames {ov.frames_done}/{ov.frames_expected}  {rate}  {eta}")
    # Suspects are for a person to review (the dashboard's review page); nothing is
    # excluded without one.
    text.append(f"\ngt suspect {ov.gt_suspect}", style="bold red" if ov.gt_suspect else "")
    if ov.gt_suspect:
        text.append(
            ": succeeded videos whose ground truth is off the 2D detections; review them"
            " (farm exclude VIDEO --reason gt_error)"
        )
    return text


def _alerts(ov: RunOverview) -> Text | None:
    """One line per alert (:mod:`farm.operator.alerts`), red for a stall, yellow for a
    warning, above the tables."""
    if not ov.alerts:
        return None
    text = Text()
    for i, a in enumerate(ov.alerts):
        since = f" (since {when(a.since)})" if a.since is not None else ""
        style = "bold red" if a.severity == "critical" else "yellow"
        head = f"stalled ({a.kind})" if a.stalled else f"warning ({a.kind})"
        text.append(("\n" if i else "") + f"! {head}: {a.message}{since}", style=style)
    return text


def _workers_table(ov: RunOverview) -> FitTable:
    cols = [
        Col("worker", kind="name"),
        Col("host", kind="name"),
        Col("device"),
        Col("current job", "job", kind="name"),
        Col("heartbeat", "beat"),
        Col("alive"),
        Col("state", kind="text"),
    ]
    styles = {"paused": "yellow", "quarantined": "red", "silent": "red", "working": "green"}
    rows: list[list[str | Text]] = []
    for w in ov.workers:
        device = w.device + (f":{w.gpu}" if w.gpu != "" else "")
        state = w.state + (f": {w.state_reason}" if w.state_reason else "")
        rows.append(
            [
                w.name,
                w.host,
                device,
                w.current_job or "-",
                f"{format_duration(w.heartbeat_age_s)} ago",
                Text("yes", style="green") if w.alive else Text("no", style="red"),
                Text(state, style=styles.get(w.state, "")),
            ]
        )
    if not ov.workers:
        rows.append(["(none registered)", "", "", "", "", "", ""])
    return FitTable("workers", cols, rows)


def _failures_table(ov: RunOverview) -> FitTable:
    classes = ", ".join(f"{k} {v}" for k, v in ov.failed_by_class.items()) or "none"
    cols = [
        Col("when", kind="number"),
        Col("job", kind="name"),
        Col("what"),
        Col("class"),
        Col("message", kind="text"),
    ]
    rows: list[list[str | Text]] = [
        [
            when(f.ts),
            f.job,
            Text(f.type, style="red" if f.type == "failed" else "yellow"),
            f.failure_class,
            first_line(f.message),
        ]
        for f in ov.recent_failures
    ]
    return FitTable(f"recent failures (failed jobs by class: {classes})", cols, rows)


def status_renderable(ov: RunOverview, *, sequences: bool = True) -> Group:
    alerts = _alerts(ov)
    parts: list[Any] = [] if alerts is None else [alerts]
    parts += [_headline(ov), _group_table("by split", ov.splits, "split")]
    if sequences:
        parts.append(_group_table("by sequence", ov.sequences, "split/sequence"))
    parts.append(_workers_table(ov))
    if ov.recent_failures or ov.failed_by_class:
        parts.append(_failures_table(ov))
    if ov.excluded_by_reason:
        parts.append(
            Text("excluded: " + ", ".join(f"{k} {v}" for k, v in ov.excluded_by_reason.items()))
        )
    return Group(*parts)


#: Below this width the ``--watch`` bars are shorter and say the states in short.
WIDE = 120


def _progress(ov: RunOverview, width: int) -> Progress:
    """Job bars (finished of total) for the run and each split, frames alongside; at
    ``width`` under :data:`WIDE` a shorter bar and the states' short names (q, run, ok)."""
    wide = width >= WIDE
    names = [f"run {ov.run}", *(g.name for g in ov.splits)]
    p = Progress(
        TextColumn("{task.description}", table_column=Column(no_wrap=True)),
        BarColumn(bar_width=40 if wide else 16),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rest]}", table_column=Column(overflow="fold")),
        auto_refresh=False,
    )

    def add(name: str, total: int, finished: int, fd: int, fe: int, jobs: dict[str, int]) -> None:
        label = (lambda k: k) if wide else (lambda k: STATE_SHORT.get(k, k))
        states = " ".join(f"{label(k)} {v}" for k, v in jobs.items() if v)
        rest = f"jobs  {fd}/{fe} frames  {states}" if wide else f"{fd}/{fe} fr  {states}"
        p.add_task(
            name.ljust(max(map(len, names))), total=max(total, 1), completed=finished, rest=rest
        )

    terminal = sum(ov.by_state.get(s, 0) for s in ("succeeded", "failed", "excluded"))
    add(names[0], ov.total, terminal, ov.frames_done, ov.frames_expected, ov.by_state)
    for g in ov.splits:
        add(g.name, g.total, g.finished, g.frames_done, g.frames_expected, g.jobs)
    return p


def status_command(
    redis_url: RedisOpt = None,
    farm_out: FarmOutOpt = None,
    run: RunOpt = None,
    watch: Annotated[
        bool, typer.Option("--watch", help="Live progress bars until the run is done.")
    ] = False,
    interval: Annotated[
        float, typer.Option("--interval", min=0.2, help="Seconds between --watch refreshes.")
    ] = 2.0,
    failures: Annotated[int, typer.Option("--failures", min=0, help="Recent failures shown.")] = 10,
    sequences: Annotated[
        bool, typer.Option("--sequences/--no-sequences", help="The per-sequence table.")
    ] = True,
    as_json: JsonOpt = False,
) -> None:
    """Jobs by state per split and sequence, frames, throughput, ETA, workers, failures,
    the succeeded videos whose ground truth the 2D check flagged (gt_suspect), and the
    alerts of a stalled run (queued work no alive worker can take)."""
    with open_ledger(redis_url, farm_out) as conn:
        tracker = RunTracker(conn.ledger, pick_run(conn.ledger, run))
        ov = overview(tracker, failures=failures)
        if as_json and not watch:
            print_json(ov.model_dump(mode="json"))
            return
        if not watch:
            console.print(status_renderable(ov, sequences=sequences))
            return
        try:
            with Live(console=console, auto_refresh=False) as live:
                while True:
                    if as_json:
                        print_json(ov.model_dump(mode="json"))
                    else:
                        live.update(
                            Group(
                                _progress(ov, console.width),
                                status_renderable(ov, sequences=sequences),
                            ),
                            refresh=True,
                        )
                    if ov.done:
                        break
                    time.sleep(interval)
                    ov = overview(tracker, failures=failures)
        except KeyboardInterrupt:
            pass
