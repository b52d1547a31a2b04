#!/usr/bin/env bash
# The main job: set up if needed, then train the default agent on the default task and
# show it learning. By default ResWM (variant full) on dm-control cartpole-swingup from
# proprioceptive state at action repeat 8 (PlaNet's for cartpole), 6000 agent steps
# (~15 min on 2 cores): a progress bar, an evaluation line every 1000 steps, and at the
# end a curve PNG and a TensorBoard folder.
#
#   docker-less-scripts/train.sh [--pixels] [--env ID] [--action-repeat K] [--steps N] [--eval-every N]
#                                [--preset NAME] [--variant V] [--agent A] [--seed S]
#                                [--name NAME] [--root DIR] [-- config overrides, e.g. train.train_ratio=64]
#
# --pixels: 64x64 frames instead (preset cpu, action repeat 2, 20000 steps: hours here).
# Runs go to DIR/NAME/ (default runs/train/); a finished one is kept and skipped, an
# unfinished one resumes.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

env="dmc/cartpole-swingup" obs=state repeat="" steps="" every="" preset="" variant=full agent=dreamer seed=0 name=train out=runs sets=()
while [ $# -gt 0 ]; do
    case "$1" in
        --pixels) obs=pixels; shift ;;
        --env) env="$2"; shift 2 ;;
        --action-repeat) repeat="$2"; shift 2 ;;
        --steps) steps="$2"; shift 2 ;;
        --eval-every) every="$2"; shift 2 ;;
        --preset) preset="$2"; shift 2 ;;
        --variant) variant="$2"; shift 2 ;;
        --agent) agent="$2"; shift 2 ;;
        --seed) seed="$2"; shift 2 ;;
        --name) name="$2"; shift 2 ;;
        --root) out="$2"; shift 2 ;;
        --) shift; while [ $# -gt 0 ]; do [ "$1" = --set ] && shift; sets+=(--set "$1"); shift; done ;;
        -h|--help) sed -n '2,15p' "$0"; exit 0 ;;
        *) echo "train.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
done
if [ "$obs" = state ]; then
    preset="${preset:-cpu,dmc-proprio}" steps="${steps:-6000}" every="${every:-1000}" repeat="${repeat:-8}"
else
    preset="${preset:-cpu}" steps="${steps:-20000}" every="${every:-2000}" repeat="${repeat:-2}"
fi
env_args=(--env-arg "obs_type=$obs" --env-arg "action_repeat=$repeat")
[[ "$env" == dmc/* ]] || env_args=()

bash docker-less-scripts/setup.sh
.venv/bin/python -m reswm_client.experiment --root "$out" --name "$name" --env "$env" "${env_args[@]}" \
    --agent "$agent" --variants "$variant" --seeds "$seed" --preset "$preset" --steps "$steps" \
    --eval-every "$every" --eval-episodes 2 --random-episodes 3 --progress "${sets[@]}"
.venv/bin/python -m reswm_client.plots "$out/$name" --budgets "" > /dev/null
run=$(dirname "$(find "$out/$name" -path "*seed$seed/summary.json" | head -n 1)")
echo
echo "train.sh: done. Run folder $run"
echo "  curve:       $(ls "$out/$name"/report/curves-*.png | head -n 1)"
echo "  TensorBoard: .venv/bin/tensorboard --logdir $run/tb   (then http://127.0.0.1:6006)"
[ -d "$run/openl" ] && echo "  open-loop predictions of the world model: $run/openl/"
.venv/bin/python - "$run" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(f"{sys.argv[1]}/metrics.jsonl")]
rand = next(r for r in rows if r["type"] == "random")["mean"]
evals = [r for r in rows if r["type"] == "eval"]
print(f"  eval return by agent step (random policy {rand:.1f}):")
for e in evals:
    print(f"    {e['agent_steps']:>6}  {e['return_mean']:7.1f} ± {e['return_std']:5.1f}   {e['wall_s'] / 60:5.1f} min")
PY
