"""The before/after table that the ledger and operator benches print.

Not a bench itself: ``bench/bench_ledger.py`` and ``bench/bench_operator.py`` import it as
a sibling (``python bench/NAME.py`` puts ``bench/`` on ``sys.path``), as the job benches
import :mod:`farm_jobs`.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from rich.table import Table


def result_table(title: str, columns: Sequence[str], rows: Iterable[Sequence[str]]) -> Table:
    """A Rich table of ``rows``: the first column (what) left-aligned, the figures right."""
    table = Table(title=title)
    table.add_column(columns[0])
    for column in columns[1:]:
        table.add_column(column, justify="right")
    for r in rows:
        table.add_row(*r)
    return table
