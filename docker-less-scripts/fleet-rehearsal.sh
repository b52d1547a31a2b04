#!/usr/bin/env bash
# The multi-machine fleet, rehearsed on one machine: a Ray cluster of a head and two more
# nodes (each its own raylet and worker processes, as `ray start` makes them on env hosts),
# the agent server on 127.0.0.1 with a token, and the fleet pointed at both. All of it runs
# in a network namespace of its own that holds only loopback: Ray's multi-node mode turns a
# given 127.0.0.1 into the machine's network address, and nothing here may listen there.
#
#   docker-less-scripts/fleet-rehearsal.sh [--out summary.json] [other fleet flags]
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
if [ -z "${RESWM_FLEET_NETNS:-}" ]; then
    exec unshare --net --pid --fork --mount-proc env RESWM_FLEET_NETNS=1 bash "$0" "$@"
fi
ip link set lo up
unset RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER  # (one-machine mode: it refuses more nodes)
py=.venv/bin/python
ray() { .venv/bin/ray "$@"; }
tmp=$(mktemp -d /tmp/reswm-fleet.XXXXXX)
server_pid=
cleanup() {
    ray stop --force > /dev/null 2>&1 || true
    [ -n "$server_pid" ] && kill "$server_pid" 2> /dev/null && wait "$server_pid" 2> /dev/null
    rm -rf "$tmp"
}
trap cleanup EXIT

# Every node and the driver hold the cluster's token (Ray's token authentication).
export RAY_AUTH_MODE=token RAY_AUTH_TOKEN="$("$py" -c 'import secrets; print(secrets.token_hex(32))')"
echo "== ray start: a head and two nodes, 1 CPU each, on 127.0.0.1"
ray start --head --node-ip-address=127.0.0.1 --port=6390 --num-cpus=1 --include-dashboard=false \
    --disable-usage-stats --temp-dir="$tmp/ray" > "$tmp/head.log" 2>&1 || { cat "$tmp/head.log"; exit 1; }
for _ in 1 2; do
    ray start --address=127.0.0.1:6390 --node-ip-address=127.0.0.1 --num-cpus=1 > "$tmp/node.log" 2>&1 ||
        { cat "$tmp/node.log"; exit 1; }
done

echo "== agent-server on 127.0.0.1:50051 with a token"
head -c 24 /dev/urandom | base64 > "$tmp/token"
target/release/agent-server --addr 127.0.0.1:50051 --preset tiny --token-file "$tmp/token" 2> "$tmp/server.log" &
server_pid=$!
for _ in $(seq 100); do grep -q "listening on" "$tmp/server.log" && break; sleep 0.1; done

echo "== the fleet: 3 workers of 4 envs, spread over the nodes"
RESWM_TOKEN="$(cat "$tmp/token")" "$py" -m reswm_client.fleet --server 127.0.0.1:50051 \
    --ray-address 127.0.0.1:6390 --workers 3 --envs-per-worker 4 --env CartPole-v1 --steps 3000 \
    --no-progress "$@"

echo "== what listens (this namespace has only loopback)"
ss -ltnp | awk 'NR > 1 { print $4, $6 }' | sort
