#!/usr/bin/env bash
# A long pixel run that is preempted: the experiment runner and its server are killed
# with SIGKILL when the run's metrics reach each step of KILL_AT, and the same sweep is
# called again each time, so the run spans several processes (issue 15). Calling this
# script again continues wherever the run stands. Results in runs/preempted/; the kills
# are listed in its run folder's kills.txt.
#
#   docker-less-scripts/preempted-run.sh                 # 50K agent steps = 100K env steps
#   KILL_AT="15000 30000" STEPS=50000 docker-less-scripts/preempted-run.sh
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash docker-less-scripts/setup.sh >&2
steps=${STEPS:-50000}
kill_at=${KILL_AT:-15000 30000}
args=(--name preempted --root runs --env dmc/cartpole-swingup --variants full --seeds 0 --preset cpu
      --set train.checkpoint_every=100 --steps "$steps" --eval-every 5000 --eval-episodes 3 --random-episodes 3)
folder=runs/preempted/dmc-cartpole-swingup/full/seed0
last_eval() {  # the step of the run's last evaluation, 0 without one
    [ -f "$folder/metrics.jsonl" ] || { echo 0; return; }
    .venv/bin/python -c "import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip().endswith('}')]
print(max([r['agent_steps'] for r in rows if r['type'] == 'eval'] or [0]))" "$folder/metrics.jsonl"
}
for at in $kill_at; do
    [ "$(last_eval)" -ge "$at" ] && continue
    setsid .venv/bin/python -m reswm_client.experiment "${args[@]}" &
    pid=$!
    while kill -0 "$pid" 2>/dev/null && [ "$(last_eval)" -lt "$at" ]; do sleep 5; done
    # Past the evaluation, into the training that follows it, as a preemption comes.
    sleep 60
    kill -9 -- "-$pid" 2>/dev/null || true
    wait "$pid" 2>/dev/null || true
    echo "$(date -u '+%Y-%m-%d %H:%M:%S UTC') killed (SIGKILL, runner and server) after the evaluation at step $(last_eval)" \
        | tee -a "$folder/kills.txt"
done
.venv/bin/python -m reswm_client.experiment "${args[@]}"
