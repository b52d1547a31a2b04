#!/usr/bin/env bash
# Runs live in runs/ (ignored by git, with checkpoints and replay), which a fresh machine
# does not have. This keeps what a report needs and what a later session's sweep needs to
# skip finished runs:
#
#   docker-less-scripts/keep-results.sh NAME            runs/NAME -> docker-less-scripts/results/NAME
#   docker-less-scripts/keep-results.sh --restore NAME  the finished runs kept -> runs/NAME
#
# Kept per run folder: run.json, config.toml, metrics.jsonl, summary.json (a finished
# run's). An unfinished run never replaces a finished one kept, nor an unfinished one kept
# that got further (more lines of metrics), except where it goes on from the finished one
# (a run extended to more --steps: the kept metrics are the start of its own, byte for
# byte); the finished run's summary.json then goes, as it went from runs/. Restored: only
# finished runs, and only where runs/NAME lacks the folder: an unfinished run has no
# checkpoint in the results, so the sweep must run it from zero.
set -euo pipefail
cd "$(dirname "$0")/.."

restore=0
if [[ "${1:-}" == "--restore" ]]; then
    restore=1
    shift
fi
name="${1:?usage: keep-results.sh [--restore] NAME}"
src="runs/$name" dst="docker-less-scripts/results/$name"
if (( restore )); then
    src="docker-less-scripts/results/$name" dst="runs/$name"
fi
[[ -d "$src" ]] || { echo "keep-results: no $src" >&2; exit 1; }

# Whether file $2 is file $1 and more: $1's bytes begin $2.
extends() {
    [[ -f "$1" && -f "$2" ]] || return 1
    local size
    size=$(stat -c %s "$1")
    (( $(stat -c %s "$2") > size )) && cmp -s -n "$size" "$1" "$2"
}

n=0
while IFS= read -r -d '' spec; do
    run="$(dirname "$spec")"
    rel="${run#"$src"/}"
    if (( restore )); then
        [[ -f "$run/summary.json" && ! -e "$dst/$rel" ]] || continue
    elif [[ ! -f "$run/summary.json" ]]; then
        # An unfinished run (one being done again, or begun again from zero on a fresh
        # machine) does not replace a kept one that finished or got further, until it has.
        kept="$dst/$rel"
        if [[ -f "$kept/summary.json" ]]; then
            if ! extends "$kept/metrics.jsonl" "$run/metrics.jsonl"; then
                echo "keep-results: $rel is unfinished; keeping the finished run in $dst" >&2
                continue
            fi
            echo "keep-results: $rel goes on from the finished run kept (extended): replacing it" >&2
            rm "$kept/summary.json"
        elif [[ -f "$run/metrics.jsonl" && -f "$kept/metrics.jsonl" ]] \
            && (( $(wc -l < "$run/metrics.jsonl") < $(wc -l < "$kept/metrics.jsonl") )); then
            echo "keep-results: $rel is behind the unfinished run kept; keeping that one in $dst" >&2
            continue
        fi
    fi
    mkdir -p "$dst/$rel"
    for f in run.json config.toml metrics.jsonl summary.json; do
        [[ -f "$run/$f" ]] && cp "$run/$f" "$dst/$rel/$f"
    done
    n=$((n + 1))
done < <(find "$src" -name run.json -print0 | sort -z)
echo "keep-results: $n run folder(s) $src -> $dst"
