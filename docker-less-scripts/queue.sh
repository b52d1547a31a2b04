#!/usr/bin/env bash
# The experiments still to run, one at a time, in order: each line of PLAN (default
# docker-less-scripts/plan.txt; blank lines and # comments skipped) is one sweep command,
# run from the repository root. A sweep skips its finished runs and resumes unfinished ones
# from their checkpoints, so the same queue started again after a stop goes on where it was;
# on a fresh machine each sweep's finished runs are restored from results/ before it starts:
#
#   mkdir -p runs/logs; setsid nohup docker-less-scripts/queue.sh [PLAN] >> runs/logs/queue.log 2>&1 &
#   pkill -TERM -f docker-less-scripts/queue.sh      # the sweep checkpoints; the queue stops
#
# SIGTERM or SIGINT goes to the command running (a sweep checkpoints its run and exits) and
# the queue ends without starting the next. A command that fails ends the queue with its
# exit status: the lines after it wait for someone to look.
# The plan is read a line at a time as the queue goes: edit it while no queue runs.
set -uo pipefail
cd "$(dirname "$0")/.."
plan="${1:-docker-less-scripts/plan.txt}"
[[ -f "$plan" ]] || { echo "queue: no plan $plan" >&2; exit 2; }

child=""
stop() {
    echo "queue: stopping" >&2
    if [[ -n "$child" ]]; then
        kill -TERM "$child" 2>/dev/null
        wait "$child"
    fi
    exit 143
}
trap stop TERM INT

while IFS= read -r line || [[ -n "$line" ]]; do
    [[ "$line" =~ ^[[:space:]]*(#|$) ]] && continue
    echo "queue: $(date -u +%FT%TZ) $line" >&2
    # A fresh machine has no runs/: the finished runs kept in results/ go back first, so
    # the sweep skips them instead of running them again (keep-results.sh).
    name=""
    [[ "$line" =~ --name[[:space:]=]+([^[:space:]]+) ]] && name="${BASH_REMATCH[1]}"
    if [[ -n "$name" && ! "$line" =~ --root && -d "docker-less-scripts/results/$name" ]]; then
        if ! docker-less-scripts/keep-results.sh --restore "$name" >&2; then
            echo "queue: could not restore $name; the lines from here are not run" >&2
            exit 1
        fi
    fi
    # exec: the signal reaches the sweep itself, not a shell around it.
    bash -c "exec $line" < /dev/null &
    child=$!
    wait "$child"
    rc=$?
    child=""
    if (( rc != 0 )); then
        echo "queue: exit status $rc; the lines after it are not run" >&2
        exit "$rc"
    fi
done < "$plan"
echo "queue: $(date -u +%FT%TZ) plan done" >&2
