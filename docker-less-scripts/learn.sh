#!/usr/bin/env bash
# The learning benchmark: ResWM (variant full) on dm-control cartpole-swingup from
# proprioceptive state, evaluated every 2000 agent steps; writes a run folder and
# prints a progress line per evaluation. ~45 min on a 2-core CPU.
#
#   docker-less-scripts/learn.sh [--steps N] [extra reswm_client.experiment args...]
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
steps=16000 extra=()
while [ $# -gt 0 ]; do
    case "$1" in
        --steps) steps="$2"; shift 2 ;;
        *) extra+=("$1"); shift ;;
    esac
done
bash docker-less-scripts/setup.sh
# Run folder: runs/learn/dmc-cartpole-swingup-obs_type=state/full/seed0 (a finished one is skipped).
.venv/bin/python -m reswm_client.experiment --name learn --env dmc/cartpole-swingup --env-arg obs_type=state \
    --variants full --seeds 0 --preset cpu,dmc-proprio --steps "$steps" --eval-every 2000 --eval-episodes 3 \
    --random-episodes 5 "${extra[@]}"
