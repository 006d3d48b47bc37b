"""The ``farm`` Typer application, on which each command module registers its commands.

Every error, click's usage errors included, prints as farm's own do: ``error: ...`` on
stderr (a usage error adds its usage line and where the help is), not in a box.
"""

from __future__ import annotations

import sys
from typing import Any

import typer
from rich.markup import escape
from typer import _click as click  # the click Typer runs on (it bundles its own)
from typer.core import TyperGroup

from farm.cli.console import stderr_console
from farm.cli.exit_codes import EXIT_CODES_HELP, ExitCode


def print_error(message: str) -> None:
    """One ``error:`` line on stderr: the style of every ``farm`` error."""
    stderr_console().print(f"[red]error:[/red] {escape(message)}", highlight=False, soft_wrap=True)


def print_click_error(exc: click.exceptions.ClickException) -> None:
    """A click error (a bad option or value) as a farm error, then the usage line."""
    ctx = getattr(exc, "ctx", None)
    if isinstance(exc, click.exceptions.NoArgsIsHelpError) and ctx is not None:
        stderr_console().print(ctx.get_help(), markup=False, highlight=False)
        return
    print_error(exc.format_message())
    if isinstance(exc, click.exceptions.UsageError) and ctx is not None:
        help_opt = ctx.help_option_names[0] if ctx.help_option_names else "--help"
        stderr_console().print(
            f"{ctx.get_usage()}\nTry '{ctx.command_path} {help_opt}' for help.",
            markup=False,
            highlight=False,
            soft_wrap=True,
        )


class FarmGroup(TyperGroup):
    """The root group: click's errors in farm's style, their exit statuses kept."""

    def main(  # type: ignore[override]
        self, *args: Any, standalone_mode: bool = True, **kwargs: Any
    ) -> Any:
        if not standalone_mode:
            return super().main(*args, standalone_mode=False, **kwargs)
        try:
            # Not standalone: click's errors come here instead of Typer's boxes; an
            # Exit (the commands' ExitCode) comes back as its status.
            rv = super().main(*args, standalone_mode=False, **kwargs)
        except click.exceptions.ClickException as exc:
            print_click_error(exc)
            sys.exit(exc.exit_code)
        except typer.Abort:
            print_error("aborted")
            sys.exit(ExitCode.FAILED)
        sys.exit(rv if isinstance(rv, int) else 0)


app = typer.Typer(
    name="farm",
    cls=FarmGroup,
    help="BlanketGen render farm: simulated blankets on 3DPW, rendered with Blender Cycles.",
    epilog=EXIT_CODES_HELP,
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
)
