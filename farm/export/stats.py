"""Dataset statistics as the paper's Results report them, per split and in total.

The paper: "The pipeline generated a total of 1275 videos (134422 frames), but 238
(38023 frames) were manually excluded, 66 (14332 frames) due to failures in the cloth
simulation, and 172 (23691 frames) due to inaccuracies caused by errors in the ground
truth", leaving 1037 videos (96399 frames). Here the same counts come per split:
*generated* (every video folder the farm finished), *excluded* by reason, videos the
export skipped for other reasons (too short, failed, incomplete), and *exported*
(with the number of annotations of occluded and unoccluded subjects). Jobs that
failed without producing a video are counted apart: they have no frames.

The paper's 172 ground-truth exclusions were found by watching every video; the
farm's ground-truth check (``result.ground_truth`` of each manifest) flags candidates
instead. Per split: *gt_checked* (generated videos that carry a check; those made
before it have none), *gt_suspect* (generated videos it flagged) and
*gt_suspect_exported* (flagged videos that are in the export: all of them, unless
an operator excluded them or the export ran with ``--exclude-suspects``). Frames are
the videos' frames, as for the other counts.

Beyond the paper, *occlusion* says how varied the blanket's occlusion is, per split:
each joint's share of the blanket annotations in which it is occluded and the number
of distinct sets of occluded joints (:mod:`farm.export.occlusion_stats`).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

from rich.console import Console
from rich.table import Table

from farm.contract import SPLITS
from farm.export.occlusion_stats import JointOcclusion


@dataclass
class Count:
    videos: int = 0
    frames: int = 0

    def add(self, frames: int) -> None:
        self.videos += 1
        self.frames += frames

    def to_dict(self) -> dict[str, int]:
        return {"videos": self.videos, "frames": self.frames}


@dataclass
class SplitStats:
    generated: Count = field(default_factory=Count)
    excluded: Count = field(default_factory=Count)
    excluded_by_reason: dict[str, Count] = field(default_factory=lambda: defaultdict(Count))
    skipped: dict[str, Count] = field(default_factory=lambda: defaultdict(Count))
    exported: Count = field(default_factory=Count)
    annotations: int = 0
    occluded_annotations: int = 0
    failed_jobs: int = 0  # failed in the ledger without a video
    gt_checked: Count = field(default_factory=Count)
    gt_suspect: Count = field(default_factory=Count)
    gt_suspect_exported: Count = field(default_factory=Count)
    #: Which joints the blanket hides, over the exported blanket annotations.
    occlusion: JointOcclusion = field(default_factory=JointOcclusion)

    def to_dict(self) -> dict:
        return {
            "generated": self.generated.to_dict(),
            "excluded": self.excluded.to_dict(),
            "excluded_by_reason": {
                k: v.to_dict() for k, v in sorted(self.excluded_by_reason.items())
            },
            "skipped": {k: v.to_dict() for k, v in sorted(self.skipped.items())},
            "exported": self.exported.to_dict(),
            "annotations": self.annotations,
            "occluded_annotations": self.occluded_annotations,
            "unoccluded_annotations": self.annotations - self.occluded_annotations,
            "failed_jobs_without_video": self.failed_jobs,
            "gt_checked": self.gt_checked.to_dict(),
            "gt_suspect": self.gt_suspect.to_dict(),
            "gt_suspect_exported": self.gt_suspect_exported.to_dict(),
            "occlusion": self.occlusion.to_dict(),
        }


#: The :class:`Count` fields of :class:`SplitStats`, summed into the total.
_COUNTS = ("generated", "excluded", "exported", "gt_checked", "gt_suspect", "gt_suspect_exported")


@dataclass
class DatasetStats:
    splits: dict[str, SplitStats] = field(default_factory=lambda: {s: SplitStats() for s in SPLITS})

    def total(self) -> SplitStats:
        t = SplitStats()
        for s in self.splits.values():
            for name in _COUNTS:
                getattr(t, name).videos += getattr(s, name).videos
                getattr(t, name).frames += getattr(s, name).frames
            for reason, c in s.excluded_by_reason.items():
                t.excluded_by_reason[reason].videos += c.videos
                t.excluded_by_reason[reason].frames += c.frames
            for why, c in s.skipped.items():
                t.skipped[why].videos += c.videos
                t.skipped[why].frames += c.frames
            t.annotations += s.annotations
            t.occluded_annotations += s.occluded_annotations
            t.failed_jobs += s.failed_jobs
            t.occlusion.add(s.occlusion)
        return t

    def to_dict(self) -> dict:
        return {
            "splits": {k: v.to_dict() for k, v in self.splits.items()},
            "total": self.total().to_dict(),
        }


def _cell(c: Count) -> str:
    return f"{c.videos} ({c.frames})" if c.videos else "–"


def stats_table(stats: DatasetStats) -> Table:
    """Videos (frames) per split: generated, excluded by reason, skipped, exported, and
    the ground-truth check's suspects (flagged, and how many of them were exported)."""
    table = Table(title="BlanketGen-3DPW statistics: videos (frames)")
    table.add_column("", style="cyan")
    cols = [*SPLITS, "total"]
    for c in cols:
        table.add_column(c, justify="right")
    per = [*(stats.splits[s] for s in SPLITS), stats.total()]
    table.add_row("generated", *(_cell(s.generated) for s in per))
    table.add_row("excluded", *(_cell(s.excluded) for s in per))
    reasons = sorted({r for s in per for r in s.excluded_by_reason})
    for r in reasons:
        table.add_row(f"  {r}", *(_cell(s.excluded_by_reason.get(r, Count())) for s in per))
    skipped = sorted({r for s in per for r in s.skipped})
    for r in skipped:
        table.add_row(f"skipped: {r}", *(_cell(s.skipped.get(r, Count())) for s in per))
    if any(s.failed_jobs for s in per):
        table.add_row("failed jobs (no video)", *(str(s.failed_jobs or "–") for s in per))
    table.add_row("[bold]exported[/bold]", *(_cell(s.exported) for s in per), end_section=True)
    # Shown only once a video carries the check: before, "–" would read as "none suspect".
    if any(s.gt_checked.videos for s in per):
        table.add_row("ground truth checked", *(_cell(s.gt_checked) for s in per))
        table.add_row("gt_suspect", *(_cell(s.gt_suspect) for s in per))
        table.add_row(
            "  gt_suspect exported",
            *(_cell(s.gt_suspect_exported) for s in per),
            end_section=True,
        )
    table.add_row(
        "annotations (occluded / other)",
        *(
            f"{s.annotations} ({s.occluded_annotations} / {s.annotations - s.occluded_annotations})"
            for s in per
        ),
    )
    table.add_row(
        "distinct sets of occluded joints",
        *(str(len(s.occlusion.sets)) if s.occlusion.annotations else "–" for s in per),
    )
    return table


def print_export_report(report, console: Console) -> None:  # noqa: ANN001 - ExportReport
    """What an export did: the statistics table, what it skipped and why, what changed."""
    console.print(stats_table(report.stats))
    if report.skipped:
        table = Table(title="Skipped")
        for col in ("video", "frames", "why", "reason"):
            table.add_column(col, overflow="fold")  # a video's name whole, on more lines
        for s in report.skipped:
            reason = s.reason + (f" ({s.note})" if s.note else "")
            table.add_row(s.key, str(s.frames), s.category, reason.splitlines()[0][:120])
        console.print(table)
    console.print(
        f"export {report.out}: {len(report.written)} videos written, {report.unchanged} unchanged,"
        f" {len(report.removed)} removed; annotations rewritten for"
        f" {', '.join(report.splits_written) or 'no split'} in {report.seconds:.2f} s"
    )
    if report.label_sources:
        counts = ", ".join(f"{n} {what}" for what, n in sorted(report.label_sources.items()) if n)
        console.print(f"ground truth and labels: {counts}")
    if report.frames_without_annotation:
        console.print(f"{report.frames_without_annotation} frames have no annotation")
    kept = report.stats.total().gt_suspect_exported.videos
    if kept:  # the check excludes nothing itself: say what is waiting for a review
        console.print(
            f"{kept} exported videos are flagged gt_suspect: review them (farm exclude VIDEO"
            " --reason gt_error), or leave them out with --exclude-suspects"
        )
