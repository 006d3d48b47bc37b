"""The ``farm`` Typer application, on which each command module registers its commands."""

from __future__ import annotations

import typer

from farm.cli.exit_codes import EXIT_CODES_HELP

app = typer.Typer(
    name="farm",
    help="BlanketGen render farm: simulated blankets on 3DPW, rendered with Blender Cycles.",
    epilog=EXIT_CODES_HELP,
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
)
