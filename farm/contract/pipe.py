"""The lines the worker and a Blender process exchange over the process's pipes.

Blender's stdout carries progress lines, and a result line when ``result.json`` could
not be written; a session (``python -m blender_jobs --serve``) reads job paths on its
stdin and frames each job between a start and an end line. The exit statuses say how a
job ended. Both sides import them from here.
"""

from __future__ import annotations

#: Progress lines on the Blender process's stdout: ``BLANKETGEN_PROGRESS {json}``.
PROGRESS_PREFIX = "BLANKETGEN_PROGRESS "
#: The line on stdout that carries the result when ``result.json`` could not be written:
#: this prefix, then the result's JSON on the same line.
RESULT_LINE_PREFIX = "BLANKETGEN_RESULT "

#: A job process's exit status: a completed stop reason, a failure, bad input, or a
#: result that could not be written to its file (it is on stdout instead).
EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_RESULT_UNWRITTEN = 0, 1, 2, 3

#: ``python -m blender_jobs --serve``: a Blender session, many jobs in one process.
SERVE_FLAG = "--serve"
#: A session's line when it takes a job, after its reset: this prefix, then JSON
#: ``{"job": n, "pid": ..., "path": ..., "reset_s": ..., "data": {kind: count}}``.
JOB_START_PREFIX = "BLANKETGEN_JOB_START "
#: A session's line when a job is over: this prefix, then JSON ``{"job": n, "path": ...,
#: "rc": status}`` (the exit status a fresh process would have ended with).
JOB_END_PREFIX = "BLANKETGEN_JOB_END "
#: A session's status for a job it refused, without running it: its reset left data of
#: an earlier job (the session exits; the worker runs the job in a fresh one).
EXIT_SESSION_UNCLEAN = 4

#: Start of the device probe's one result line (``python -m blender_jobs.probe``).
PROBE_PREFIX = "FARM-PROBE "
