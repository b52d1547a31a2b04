#!/usr/bin/env bash
# The main job: set up if needed, start the agent server, drive the default task
# with the default agent, stop the server cleanly.
#
#   docker-less-scripts/train.sh [--steps N] [--env ID] [--preset NAME] [--port P] [-- server args...]
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

steps=5000 env="dmc/cartpole-swingup" preset="cpu" port=50051 server_args=()
while [ $# -gt 0 ]; do
    case "$1" in
        --steps) steps="$2"; shift 2 ;;
        --env) env="$2"; shift 2 ;;
        --preset) preset="$2"; shift 2 ;;
        --port) port="$2"; shift 2 ;;
        --) shift; server_args=("$@"); break ;;
        -h|--help) sed -n '2,6p' "$0"; exit 0 ;;
        *) echo "train.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
done

bash docker-less-scripts/setup.sh
mkdir -p runs
log="runs/server-$(date +%Y%m%d-%H%M%S).log"
./target/release/agent-server --addr "127.0.0.1:$port" --preset "$preset" "${server_args[@]}" 2>"$log" &
server=$!
stop_server() {
    if kill -0 "$server" 2>/dev/null; then
        kill -TERM "$server"
        wait "$server" || true
    fi
}
trap stop_server EXIT

for _ in $(seq 100); do
    grep -q "listening on" "$log" && break
    kill -0 "$server" 2>/dev/null || { cat "$log" >&2; exit 1; }
    sleep 0.1
done
echo "train.sh: server up on 127.0.0.1:$port (log: $log)"
.venv/bin/python -m reswm_client --server "127.0.0.1:$port" run --env "$env" --steps "$steps"
stop_server
echo "train.sh: server stopped ($(tail -n 1 "$log" | sed 's/\x1b\[[0-9;]*m//g'))"
