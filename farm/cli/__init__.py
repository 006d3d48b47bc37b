"""The ``farm`` command line (Typer). Each stage adds its commands from its own module
to :data:`farm.cli.app.app`; importing the package registers them all."""

from __future__ import annotations

from farm.cli import (
    dashboard_commands,
    data_commands,
    export_commands,
    farm_commands,
    job_commands,
    operator_commands,
)
from farm.cli.app import app

__all__ = [
    "app",
    "dashboard_commands",
    "data_commands",
    "export_commands",
    "farm_commands",
    "job_commands",
    "operator_commands",
]
