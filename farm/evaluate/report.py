"""The paper's results table (and the per-joint breakdown) rendered with Rich.

Table 1 mirrors the paper's Table I: one row per model, PA-MPJPE in mm on the
unoccluded subjects ("3DPW") and on the subjects under a blanket ("BlanketGen-3DPW"),
for the 14 H36M-derived joints (the paper's and HybrIK's headline number) and for the
24 SMPL joints (the official 3DPW protocol). The best value per column is bold, as in
the paper. Table 2 gives each joint's error where the blanket mask hides it and where
it does not.
"""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

from farm.evaluate.keypoint_scores import PCK_THRESHOLDS, SUBSETS, KeypointScores
from farm.evaluate.scores import ModelScores

_SET_TITLES = {"lsp14": "14 joints", "smpl24": "24 SMPL joints"}


def _fmt(value: float | None, best: float | None) -> str:
    if value is None:
        return "–"
    text = f"{value:.2f}"
    return f"[bold]{text}[/bold]" if best is not None and abs(value - best) < 1e-9 else text


def _best(values: list[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return min(present) if len(present) > 1 else None


def results_table(models: list[ModelScores], split: str) -> Table:
    """The paper's table: rows are models, columns unoccluded / occluded per joint set."""
    sets = [s for s in _SET_TITLES if any(s in m.sets for m in models)]
    table = Table(title=f"PA-MPJPE (mm, lower is better) on the {split} split")
    table.add_column("Model", style="cyan")
    columns: list[tuple[str, str]] = []
    for s in sets:
        for attr, title in (("unoccluded_mm", "3DPW"), ("occluded_mm", "BlanketGen-3DPW")):
            table.add_column(f"{title}↓\n{_SET_TITLES[s]}", justify="right")
            columns.append((s, attr))
    bests = [
        _best([getattr(m.sets[s], attr) if s in m.sets else None for m in models])
        for s, attr in columns
    ]
    for m in models:
        cells = [
            _fmt(getattr(m.sets[s], attr) if s in m.sets else None, best)
            for (s, attr), best in zip(columns, bests, strict=True)
        ]
        table.add_row(m.name, *cells)
    first = next((m.sets[s] for m in models for s in sets if s in m.sets), None)
    if first is not None:
        table.caption = (
            f"3DPW: {first.n_unoccluded} unoccluded subject annotations; "
            f"BlanketGen-3DPW: {first.n_occluded} annotations of subjects under a blanket"
        )
    return table


def per_joint_table(models: list[ModelScores], joint_set: str) -> Table | None:
    """Per-joint PA-MPJPE where the blanket mask hides the joint and where it does not."""
    present = [m for m in models if joint_set in m.sets]
    if not present:
        return None
    ref = present[0].sets[joint_set]
    table = Table(title=f"Per-joint PA-MPJPE (mm), {_SET_TITLES[joint_set]}, by blanket mask")
    table.add_column("Joint", style="cyan")
    table.add_column("n visible", justify="right")
    table.add_column("n hidden", justify="right")
    for m in present:
        table.add_column(f"{m.name}\nvisible", justify="right")
        table.add_column(f"{m.name}\nhidden", justify="right")
    for j, name in enumerate(ref.joint_names):
        cells = [str(ref.per_joint_visible_n[j]), str(ref.per_joint_occluded_n[j])]
        for m in present:
            s = m.sets[joint_set]
            cells += [_fmt(s.per_joint_visible_mm[j], None), _fmt(s.per_joint_occluded_mm[j], None)]
        table.add_row(name, *cells)
    cells = [str(sum(ref.per_joint_visible_n)), str(sum(ref.per_joint_occluded_n))]
    for m in present:
        s = m.sets[joint_set]
        cells += [_fmt(s.visible_joints_mm, None), _fmt(s.occluded_joints_mm, None)]
    table.add_row("[bold]all joints[/bold]", *cells, end_section=True)
    return table


def print_report(models: list[ModelScores], split: str, console: Console | None = None) -> None:
    console = console or Console()
    console.print(results_table(models, split))
    for s in _SET_TITLES:
        table = per_joint_table(models, s)
        if table is not None:
            console.print(table)


def _pct(value: float | None) -> str:
    return "–" if value is None else f"{100.0 * value:.2f}"


def keypoint_table(models: list[KeypointScores], split: str) -> Table:
    """2D scores: one row per model and keypoint subset (all, visible, under the
    blanket): OKS AP, PCK@0.05, PCK@0.2 (higher is better) and NME (lower), in %."""
    table = Table(title=f"2D keypoints (COCO's 17) on the {split} split, in %")
    for col in ("Model", "keypoints", "n", "OKS AP↑", *(f"PCK@{a}↑" for a in PCK_THRESHOLDS),
                "NME↓"):  # fmt: skip
        table.add_column(col, justify="left" if col in ("Model", "keypoints") else "right")
    titles = {"all": "all", "visible": "visible (v=2)", "occluded": "under the blanket (v=1)"}
    for m in models:
        for i, subset in enumerate(SUBSETS):
            table.add_row(
                m.name if i == 0 else "", titles[subset], str(m.keypoints[subset]),
                _pct(m.ap[subset]), *(_pct(m.pck[str(a)][subset]) for a in PCK_THRESHOLDS),
                _pct(m.nme[subset]), end_section=i == len(SUBSETS) - 1,
            )  # fmt: skip
    first = models[0] if models else None
    if first is not None:
        table.caption = (
            f"{first.annotations} annotations; PCK within a * max(box w, h); NME: distance /"
            " sqrt(box w * h); OKS AP: COCOeval"
            + "".join(
                f"; {m.name}: {m.unmatched} annotations without a prediction"
                for m in models
                if m.unmatched
            )
        )
    return table


def print_keypoint_report(
    models: list[KeypointScores], split: str, console: Console | None = None
) -> None:
    (console or Console()).print(keypoint_table(models, split))
