"""``farm runs``, ``status``, ``requeue``, ``exclude``, ``include``, ``cancel``, ``pause``,
``resume``, ``priority``, ``logs``, ``workers``: registered here, in the order ``farm --help`` lists
them; each group of commands lives in a module of its own.

Every command reads the ledger the workers write: ``--redis URL`` on a cluster,
``--farm-out OUT`` for a local run (live, or ended: see :mod:`farm.scheduler.connection`),
else ``FARM_REDIS_URL`` (the options: :mod:`farm.cli.options`). ``--json`` prints one
JSON document on stdout for scripts; everything else is Rich tables for people, whose
name columns fold rather than cut a name (:mod:`farm.cli.console`). A refusal of the
ledger because of a job's or run's state exits with ``ExitCode.CONFLICT``
(:mod:`farm.cli.exit_codes`), bad input with ``ExitCode.USAGE``
(:mod:`farm.cli.operator_common`).
"""

from __future__ import annotations

from farm.cli.app import app
from farm.cli.operator_jobs import cancel_command, exclude_command, include_command
from farm.cli.operator_logs import logs_command
from farm.cli.operator_requeue import requeue_command
from farm.cli.operator_runlist import runs_app
from farm.cli.operator_runs import pause_command, priority_command, resume_command
from farm.cli.operator_status import status_command
from farm.cli.operator_workers import workers_app

app.add_typer(runs_app, name="runs")
app.command("status")(status_command)
app.command("requeue")(requeue_command)
app.command("exclude")(exclude_command)
app.command("include")(include_command)
app.command("cancel")(cancel_command)
app.command("pause")(pause_command)
app.command("resume")(resume_command)
app.command("priority")(priority_command)
app.command("logs")(logs_command)
app.add_typer(workers_app, name="workers")
