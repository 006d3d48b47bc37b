#!/bin/sh
# Health of a `farm worker`, from its health file ($FARM_HEARTBEAT_FILE).
#
# The worker rewrites the file at each beat of its loop (every few seconds, idle or
# busy), whether or not Redis answered; its first word says how the worker is:
#   ok         the ledger heartbeat went through: it takes work
#   degraded   Redis is unreachable (the rest of the line says since when and why):
#              the worker is alive and a render in progress goes on, but it can take
#              no new work until Redis is back
# Two checks read it:
#   liveness   (default) the file is younger than MAX_AGE seconds: the worker's loop
#              is alive. A Redis outage does not fail it, so an orchestrator never
#              kills workers mid-render because Redis restarted; a stuck loop does.
#   readiness  (--ready) fresh AND `ok`: a degraded worker reports not-ready (and says
#              why) while Redis is away, and ready again once it is back.
# It reads a local file on purpose: no Python start-up per probe and no load on
# Redis, so a probe every few seconds on hundreds of workers is free. Used by the
# image's HEALTHCHECK and compose (liveness) and by the Kubernetes startup, liveness
# and readiness probes.
#
# Usage: farm-healthcheck.sh [--ready] [MAX_AGE_SECONDS]
#        (MAX_AGE default: FARM_HEARTBEAT_MAX_AGE_S or 120)
set -eu

ready=0
if [ "${1:-}" = --ready ]; then
    ready=1
    shift
fi
file=${FARM_HEARTBEAT_FILE:-/tmp/farm-heartbeat}
max_age=${1:-${FARM_HEARTBEAT_MAX_AGE_S:-120}}
case "$max_age" in '' | *[!0-9]*)
    echo "farm-healthcheck: MAX_AGE must be a whole number of seconds, got '$max_age'" >&2
    exit 2
    ;;
esac

if [ ! -e "$file" ]; then
    echo "farm-healthcheck: no heartbeat file $file (the worker has not started its heartbeat)" >&2
    exit 1
fi
age=$(($(date +%s) - $(stat -c %Y "$file")))
if [ "$age" -ge "$max_age" ]; then
    echo "farm-healthcheck: heartbeat $file is ${age}s old (limit ${max_age}s): the worker's loop is stuck" >&2
    exit 1
fi
# The first line, at most 300 characters (a file that is not ours must not flood a log).
state=$(head -n 1 "$file" | cut -c 1-300)
if [ "$ready" = 1 ]; then
    case "$state" in
    ok | "ok "*) ;;
    *)
        echo "farm-healthcheck: not ready: ${state:-no state in $file}" >&2
        exit 1
        ;;
    esac
fi
echo "farm-healthcheck: heartbeat ${age}s old: ${state:-ok}"
