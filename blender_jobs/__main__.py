"""``python -m blender_jobs JOB.json``: one job in one process, always with a result
(:mod:`blender_jobs.job_file`); ``python -m blender_jobs --serve``: a session
(:mod:`blender_jobs.session`).

Exit status (:mod:`farm.contract.pipe`): 0 for any completed stop reason, 2 for bad
input, 1 for every other failure, 3 when the result could not be written to its file.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

from blender_jobs.job_file import on_sigterm, run_job_file
from blender_jobs.session import serve
from farm.contract import EXIT_BAD_INPUT, SERVE_FLAG


def main(argv: list[str]) -> int:
    """``python -m blender_jobs JOB.json``: one job, then exit with its status;
    ``python -m blender_jobs --serve``: a session (:func:`serve`)."""
    started = time.perf_counter()
    if argv[1:] == [SERVE_FLAG]:
        return serve(sys.stdin)
    if len(argv) != 2:
        print(f"usage: python -m blender_jobs JOB.json | {SERVE_FLAG}", file=sys.stderr)
        return EXIT_BAD_INPUT
    signal.signal(signal.SIGTERM, on_sigterm)
    return run_job_file(Path(argv[1]), started)


if __name__ == "__main__":
    sys.exit(main(sys.argv))
