"""The options that find and act on a ledger, declared once for every command.

``farm status``, ``requeue``, ``exclude``, ``include``, ``cancel``, ``pause``,
``resume``, ``logs``, ``dashboard`` and ``export`` all read the ledger the workers
write, and ``farm submit`` writes one. They used to declare ``--redis``,
``--farm-out`` and ``--run`` each their own way, and ``--farm-out`` came to mean two
things (a local run's folder; the export's "farm output root, a path or s3://").
Here each concept has one name, one type and one help text:

- ``--redis URL``: a cluster's ledger (default: ``FARM_REDIS_URL``).
- ``--farm-out DIR``: the ``--out`` folder of a local ``farm run``, where its ledger
  (its own Redis) and its videos are, live or ended.
- ``--output-root``: where a run's videos are when that is not where the ledger says
  (``farm export``: a path or an object store's URL; ``farm dashboard``: a path here),
  declared by those two commands.
- ``--run NAME``: which run of the ledger (default: the only one).

The run options of ``farm run``, ``submit`` and ``job`` are in :mod:`farm.cli.run_options`.
"""

from __future__ import annotations

import functools
import inspect
import typing
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer

REDIS_HELP = "The ledger's Redis URL: redis://:PASSWORD@HOST:PORT/DB, rediss:// for TLS."

#: ``--redis`` where the ledger may also come from ``--farm-out`` (or, when neither is
#: given, ``FARM_REDIS_URL``: :func:`farm.scheduler.connection.connect` reads it, so it
#: is not an ``envvar`` here, where it would hide a ``--farm-out``).
RedisOpt = Annotated[
    str | None, typer.Option("--redis", help=REDIS_HELP + " Default: FARM_REDIS_URL.")
]
#: ``--redis`` where there must be one (``farm submit`` queues onto a cluster).
RequiredRedisOpt = Annotated[str, typer.Option("--redis", envvar="FARM_REDIS_URL", help=REDIS_HELP)]
FarmOutOpt = Annotated[
    Path | None,
    typer.Option(
        "--farm-out",
        file_okay=False,
        help="The --out folder of a local `farm run`: its ledger (its own Redis, live or"
        " ended) and its videos.",
    ),
]
#: ``--run`` of the commands that read a ledger (``farm run`` / ``submit`` name a new
#: or resumed run with :data:`farm.cli.run_options.RunName`).
RunOpt = Annotated[
    str | None, typer.Option("--run", help="Run name (default: the only run in the ledger).")
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print JSON for scripts.")]
ByOpt = Annotated[str | None, typer.Option("--by", help="Who is recorded (default: user@host).")]
JobArg = Annotated[str, typer.Argument(help="Job id (run/split/video) or video name.")]


@dataclass(frozen=True)
class Target:
    """Where an operator command finds the ledger (``--redis`` or ``--farm-out``), which
    run (``--run``), who acts (``--by``) and how it answers (``--json``)."""

    by: str | None = None
    redis_url: str | None = None
    farm_out: Path | None = None
    run: str | None = None
    as_json: bool = False


#: The options that make a :class:`Target`, as a command declares them.
_TARGET_OPTIONS: tuple[tuple[str, Any, Any], ...] = (
    ("by", ByOpt, None),
    ("redis_url", RedisOpt, None),
    ("farm_out", FarmOutOpt, None),
    ("run", RunOpt, None),
    ("as_json", JsonOpt, False),
)


def with_target(*, run: bool = True) -> Callable[[Callable[..., None]], Callable[..., None]]:
    """Declare the target options once for a command: ``fn(..., target)`` becomes a
    command that takes its own parameters, then ``--by``, ``--redis``, ``--farm-out``,
    ``--run`` (unless ``run`` is False) and ``--json``, and gets them as one
    :class:`Target`."""

    def wrap(fn: Callable[..., None]) -> Callable[..., None]:
        hints = typing.get_type_hints(fn, include_extras=True)
        own = [
            p.replace(annotation=hints[p.name])
            for p in inspect.signature(fn).parameters.values()
            if p.name != "target"
        ]
        names = [n for n, _, _ in _TARGET_OPTIONS if run or n != "run"]
        extra = [
            inspect.Parameter(n, inspect.Parameter.KEYWORD_ONLY, default=d, annotation=a)
            for n, a, d in _TARGET_OPTIONS
            if n in names
        ]

        @functools.wraps(fn)
        def command(*args: Any, **kwargs: Any) -> None:
            target = Target(**{n: kwargs.pop(n) for n in names})
            fn(*args, **kwargs, target=target)

        command.__signature__ = inspect.Signature(own + extra, return_annotation=None)  # type: ignore[attr-defined]
        command.__annotations__ = {p.name: p.annotation for p in own + extra}
        del command.__wrapped__  # Typer must read the new signature, not fn's
        return command

    return wrap


__all__ = [
    "REDIS_HELP",
    "Target",
    "ByOpt",
    "FarmOutOpt",
    "JobArg",
    "JsonOpt",
    "RedisOpt",
    "RequiredRedisOpt",
    "RunOpt",
    "with_target",
]
