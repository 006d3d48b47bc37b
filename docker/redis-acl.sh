#!/bin/sh
# Writes the farm's Redis ACL users (least privilege in Redis) to stdout, as
# `user` directives for a redis.conf; the start command of every deployment appends
# them to the config it generates (compose, Kubernetes, the Slurm how-to).
#
# Why users and not one password: with `requirepass`, every component holds the same
# all-powerful password, and on Redis 6 `CONFIG SET dir/dbfilename` with it rewrites
# Redis's files. Here each role has its own password (a secret of its own) and only
# what that role uses, found by running a real worker, `farm submit` and the operator
# commands against a Redis with these users and an empty `ACL LOG`
# (tests/test_redis_acl.py):
#   default        the admin (same password): a client that does not log in can do
#                  nothing, and the append-only file replays (see the end)
#   admin          everything: for whoever operates Redis itself (health checks,
#                  backups, `redis-cli`), never given to a farm component
#   farm-worker    the ledger's keys and the broker's queues; the control keys
#                  (<prefix>:ctl:*: a run's pause, priority and exclusions) read-only, so a worker
#                  cannot pause a run, change its priority or exclude a video (Redis 7; see below for 6)
#   farm-operator  dashboard and `farm status/requeue/exclude/include/cancel/pause/
#                  resume/priority/logs`: the ledger's keys, control keys included, and
#                  the queues (requeue and resume publish, priority moves messages)
#   farm-submit    `farm submit`: the ledger's keys, the queues, the control keys
#                  read-only (it reads whether the run is paused) but the priorities
#                  (<prefix>:ctl:priority:*, `farm submit --priority`)
# No farm user gets CONFIG, DEBUG, MODULE, SHUTDOWN, SAVE/BGSAVE, FLUSHALL/FLUSHDB,
# MIGRATE, KEYS, ACL changes or CLIENT KILL (all in @admin or @dangerous, taken away
# after the categories are given), nor any Pub/Sub channel (the farm turns Celery's
# remote control off, farm/broker/celery_app.py, so nothing of it uses one).
#
# What these users cannot separate (Redis ACLs limit commands and keys, not which Lua
# script runs: EVAL takes any script): a worker writes the job records (<prefix>:job:*,
# the run's state sets, counters and events, the run's hash) in its claim, heartbeat
# and completion scripts, so a worker's password can rewrite a job's state. What an
# operator decides lives in the control keys instead: a run's pause and priority, and
# its exclusions (<prefix>:ctl:excluded:<run>, the operator's record of each
# excluded video). The export, the review pages and the counts by reason read the
# exclusions from there, and the exclude, include and requeue scripts write them
# first, so a worker's password is refused before the job changes and a job hash
# rewritten to 'excluded' takes nothing out of the dataset.
#
# Passwords are written as SHA-256 hashes (`#<hex>`): the generated config holds no
# password, and a password may contain any character (a config line would need it
# quoted). A password is a file's content without its final newline, as the farm's
# entry point reads it (docker/farm-entrypoint.sh).
#
# Usage: redis-acl.sh ADMIN_FILE WORKER_FILE OPERATOR_FILE SUBMIT_FILE
# Environment:
#   FARM_KEY_PREFIX  the ledger's key prefix (default bg), as the farm's settings
#   FARM_QUEUE       the Celery queue (default blanketgen), as the farm's settings
#   FARM_REDIS_ACL_VERSION  7 (default where `redis-server --version` says 7 or newer,
#                    or there is no redis-server to ask) or 6. Redis 6 has no read-only
#                    key permissions (`%R~`, Redis 7): there a worker must be given
#                    the control keys read-write (it reads a run's pause flag in its
#                    claim), so on Redis 6 a worker's (or submit's) password CAN pause a run or exclude a video. The
#                    commands are limited all the same (no CONFIG etc.). Redis 6.0
#                    also lacks `resetchannels` (6.2); Pub/Sub commands are not granted
#                    there either.
set -eu

die() {
    echo "redis-acl.sh: $*" >&2
    exit 64
}

[ "$#" -eq 4 ] || die "usage: redis-acl.sh ADMIN_FILE WORKER_FILE OPERATOR_FILE SUBMIT_FILE"

prefix=${FARM_KEY_PREFIX:-bg}
queue=${FARM_QUEUE:-blanketgen}
# The farm's settings accept these characters only (farm/settings.py); none is a glob
# character, so the patterns below match the farm's keys and nothing wider.
case "$prefix" in '' | *[!A-Za-z0-9_.-]*) die "FARM_KEY_PREFIX must match [A-Za-z0-9_.-]+, got '$prefix'" ;; esac
case "$queue" in '' | *[!A-Za-z0-9_.-]*) die "FARM_QUEUE must match [A-Za-z0-9_.-]+, got '$queue'" ;; esac

version=${FARM_REDIS_ACL_VERSION:-}
if [ -z "$version" ]; then
    version=7
    if command -v redis-server >/dev/null 2>&1; then
        major=$(redis-server --version | sed -n 's/.* v=\([0-9][0-9]*\)\..*/\1/p')
        [ -n "$major" ] && [ "$major" -lt 7 ] && version=6
    fi
fi
case "$version" in 6 | 7) ;; *) die "FARM_REDIS_ACL_VERSION must be 6 or 7, got '$version'" ;; esac

hash_of() {
    [ -r "$1" ] || die "$1: the password file does not exist or is not readable"
    pw=$(cat "$1")
    [ -n "$pw" ] || die "$1: the password file is empty"
    printf '%s' "$pw" | sha256sum | cut -c1-64
}
admin=$(hash_of "$1")
worker=$(hash_of "$2")
operator=$(hash_of "$3")
submit=$(hash_of "$4")

# Commands: what the farm calls (redis-py, Lua scripts, kombu), by category, then the
# administrative and dangerous ones taken away again. INFO (@dangerous) is given back:
# the maintenance reads `INFO server` (run_id: a Redis restart). TIME is in no
# category the farm is given; the ledger reads the server's clock.
commands="-@all +@read +@write +@scripting +@transaction +@connection -@admin -@dangerous +info +time"
# The ledger's key namespaces but the control keys (farm/scheduler/ledger.py, lua/).
ledger="~$prefix:job:* ~$prefix:run:* ~$prefix:runs ~$prefix:leases ~$prefix:retries ~$prefix:reap_hold_until ~$prefix:reaper_seen_at ~$prefix:ledger_id ~$prefix:broker:* ~$prefix:lock:* ~$prefix:worker:* ~$prefix:workers"
control="~$prefix:ctl:*"
priority="~$prefix:ctl:priority:*"
# kombu's keys for the farm's queues: the queue lists (<queue>, <queue>.simulate,
# <queue>.render and their priority lists <queue>\x06\x16N), the exchange bindings and
# the unacked messages of workers (task_acks_late).
broker="~$queue* ~_kombu.binding* ~unacked*"

if [ "$version" = 7 ]; then
    channels="resetchannels"
    everything="~* &* +@all"
    worker_control="%R$control"
else
    channels=""
    everything="~* +@all"
    worker_control="$control"
    echo "redis-acl.sh: Redis 6 has no read-only keys (%R~): farm-worker and farm-submit get the control keys read-write, so their passwords can pause a run; use Redis 7 to prevent that" >&2
fi

# `default` is the admin, behind the admin's password, not `off`: Redis replays the
# MULTI/EXEC blocks of its append-only file as `default` and checks its ACL again at
# each EXEC (redis/redis#14541; Debian's 7.0 does), so with `default off` a restart
# silently dropped every transaction of the ledger (tests/test_redis_acl.py). A client
# that does not log in is still refused everything (NOAUTH): `default` has a password.
echo "user default on resetpass #$admin $everything"
echo "user admin on resetpass #$admin $everything"
echo "user farm-worker on resetpass #$worker resetkeys $channels $commands $ledger $worker_control $broker"
echo "user farm-operator on resetpass #$operator resetkeys $channels $commands $ledger $control $broker"
echo "user farm-submit on resetpass #$submit resetkeys $channels $commands $ledger $worker_control $priority $broker"
