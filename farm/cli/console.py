"""The Rich consoles of the ``farm`` commands: whole names on a terminal and in a pipe.

Rich fits everything into the console's width, 80 columns when it cannot ask a
terminal, and cuts what does not fit with "…": a job id or video name cut short in
``farm status | grep`` or a CI log is a name nobody can paste back into ``farm logs``.
So on a terminal the tables keep names whole (:mod:`farm.util.tables`), and when
the output is not a terminal the console is
:data:`PIPE_WIDTH` wide, whatever ``COLUMNS`` says, so every row stays whole on one
line. A width given explicitly (tests) is kept as given.
"""

from __future__ import annotations

from typing import Any

from rich.console import Console, ConsoleDimensions

#: The width of a console that does not write to a terminal: more than any row of the
#: farm's tables needs, so nothing is wrapped or cut in a pipe or a log file.
PIPE_WIDTH = 1000


class FarmConsole(Console):
    """A :class:`rich.console.Console` that is :data:`PIPE_WIDTH` wide when it does not
    write to a terminal (decided at each print: a test runner swaps the streams)."""

    def __init__(self, *args: Any, width: int | None = None, **kwargs: Any) -> None:
        super().__init__(*args, width=width, **kwargs)
        self._fixed_width = width is not None

    @property
    def size(self) -> ConsoleDimensions:
        size = Console.size.fget(self)  # type: ignore[attr-defined]
        if self._fixed_width or self.is_terminal:
            return size
        return ConsoleDimensions(PIPE_WIDTH, size.height)

    @size.setter
    def size(self, new_size: tuple[int, int]) -> None:
        Console.size.fset(self, new_size)  # type: ignore[attr-defined]
        self._fixed_width = True

    @property
    def width(self) -> int:
        return self.size.width

    @width.setter
    def width(self, width: int) -> None:
        self._width = width
        self._fixed_width = True


def stdout_console() -> FarmConsole:
    """The console for a command's results (tables, reports): standard output."""
    return FarmConsole()


def stderr_console() -> FarmConsole:
    """The console for errors, warnings and progress: standard error, so that a
    command's standard output stays what scripts read (``--json``)."""
    return FarmConsole(stderr=True)


__all__ = ["PIPE_WIDTH", "FarmConsole", "stderr_console", "stdout_console"]
