"""Tables that stay readable at any width: whole headers, whole names, no line too long.

A :class:`FitTable` decides its layout when it is drawn, from the width it is given
(80 columns on a narrow terminal, the wide console of a pipe):

1. full headers, when every column fits whole;
2. else short headers (``q`` for ``queued``), and a legend line under the table says
   what each short header means;
3. else a name that does not fit beside the numbers stands in its cell as a reference
   (``#1``) and is written whole on a line of its own under the table.

A name is never cut, nor folded onto more lines unless it is longer than the whole
width (then only on its own line under the table); text columns (a state reason, a
message) may wrap, numbers never.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from rich.console import Console, ConsoleOptions, RenderResult
from rich.measure import Measurement
from rich.table import Table
from rich.text import Text

Kind = Literal["name", "number", "text"]

#: The least width a text column is left before names become references.
TEXT_MIN_WIDTH = 12


@dataclass(frozen=True)
class Col:
    """A column: its header, a short header (with what it means in the legend), its kind."""

    header: str
    short: str | None = None
    kind: Kind = "number"
    style: str = ""

    def head(self, short: bool) -> str:
        return self.short if short and self.short else self.header


Cell = str | Text


def _plain(cell: Cell) -> str:
    return cell.plain if isinstance(cell, Text) else cell


class FitTable:
    """A table of :class:`Col` columns and rows of cells laid out to the width given."""

    def __init__(
        self, title: str | None, cols: Sequence[Col], rows: Sequence[Sequence[Cell]]
    ) -> None:
        self.title = title
        self.cols = list(cols)
        self.rows = [list(r) for r in rows]
        self.footer: list[Cell] | None = None

    def add_total(self, row: Sequence[Cell]) -> None:
        """A last row, under a rule (a total)."""
        self.footer = list(row)

    # -- layout -------------------------------------------------------------------------

    def _all_rows(self) -> list[list[Cell]]:
        return self.rows + ([self.footer] if self.footer is not None else [])

    def _natural(self, i: int, short: bool) -> int:
        cells = [len(_plain(r[i])) for r in self._all_rows()]
        return max([len(self.cols[i].head(short)), *cells])

    def _chrome(self) -> int:
        return 3 * len(self.cols) + 1  # edges, separators and a space each side

    def _fits(self, short: bool, width: int) -> bool:
        return sum(self._natural(i, short) for i in range(len(self.cols))) + self._chrome() <= width

    def _name_widths(self, width: int) -> dict[int, int]:
        """How wide each name column may be at ``width`` with short headers."""
        names = [i for i, c in enumerate(self.cols) if c.kind == "name"]
        fixed = sum(
            self._natural(i, True)
            if c.kind == "number"
            else min(self._natural(i, True), TEXT_MIN_WIDTH)
            for i, c in enumerate(self.cols)
            if c.kind != "name"
        )
        floors = {i: max(len(self.cols[i].head(True)), 4) for i in names}
        left = max(width - self._chrome() - fixed - sum(floors.values()), 0)
        out: dict[int, int] = {}
        for n, i in enumerate(sorted(names, key=lambda i: self._natural(i, True))):
            extra = min(max(self._natural(i, True) - floors[i], 0), left // (len(names) - n))
            out[i] = floors[i] + extra
            left -= extra
        return out

    def layout(self, width: int) -> tuple[Table, list[Text]]:
        """The table and the lines under it (legend, names by reference) for ``width``."""
        short = not self._fits(False, width)
        widths = self._name_widths(width) if short and not self._fits(True, width) else {}
        refs: list[tuple[str, str]] = []

        def cell(i: int, value: Cell) -> Cell:
            limit = widths.get(i)
            if limit is None or len(_plain(value)) <= limit:
                return value
            refs.append((f"#{len(refs) + 1}", _plain(value)))
            return refs[-1][0]

        t = Table(title=self.title, title_justify="left", expand=False)
        for i, c in enumerate(self.cols):
            head = c.head(short)
            if c.kind == "name":
                t.add_column(head, no_wrap=True, overflow="ellipsis", min_width=widths.get(i))
            elif c.kind == "number":
                t.add_column(
                    head, justify="right", no_wrap=True, style=c.style, min_width=len(head)
                )
            else:
                t.add_column(head, overflow="fold", min_width=min(len(head), TEXT_MIN_WIDTH))
        for row in self.rows:
            t.add_row(*(cell(i, v) for i, v in enumerate(row)))
        if self.footer is not None:
            t.add_section()
            t.add_row(*(cell(i, v) for i, v in enumerate(self.footer)))
        under: list[Text] = []
        if short:
            legend = [f"{c.short} {c.header}" for c in self.cols if c.short]
            if legend:
                under.append(Text("  ".join(legend), style="dim"))
        for ref, name in refs:  # only a name longer than the whole width is cut in lines
            line = f"{ref} {name}"
            under += [Text(line[i : i + width]) for i in range(0, len(line), max(width, 1))]
        return t, under

    # -- rich ---------------------------------------------------------------------------

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        table, under = self.layout(options.max_width)
        yield table
        yield from under

    def __rich_measure__(self, console: Console, options: ConsoleOptions) -> Measurement:
        table, _ = self.layout(options.max_width)
        return Measurement.get(console, options, table)


__all__ = ["Col", "FitTable"]
