#!/usr/bin/env bash
# Every benchmark, one after another: gradient step per preset (and at the DreamerV3
# reference sizes, in bfloat16 and in float32), the acting forward pass alone,
# Act latency / throughput over loopback gRPC, the client loop, replay. Run it on an
# otherwise idle machine; 7-15 minutes on 2 cores. The tables go to stdout and to
# docker-less-scripts/results/bench/bench.md.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash docker-less-scripts/setup.sh >&2
cargo build --release --quiet -p agent-server -p reswm-bench --bins
bin="${CARGO_TARGET_DIR:-$root/target}/release"
export RESWM_SERVER_BIN="$bin/agent-server"
mkdir -p docker-less-scripts/results/bench
out=docker-less-scripts/results/bench/bench.md
{
    echo "# bench.sh, $(date -u '+%Y-%m-%d %H:%M UTC')"
    echo
    echo "$(lscpu | sed -n 's/^Model name: *//p'), $(nproc) cores, $(free -g | awk '/Mem:/ {print $2}') GiB;" \
         "load average before: $(cut -d' ' -f1-3 /proc/loadavg)"
    echo
    echo "## Gradient step (bench-train, 2 libtorch threads)"
    echo
    "$bin/bench-train" --presets "tiny cpu cpu,dmc-proprio dv3-small dv3-default paper" --steps 3
    echo
    echo "The DreamerV3 reference sizes in float32 throughout:"
    echo
    "$bin/bench-train" --presets "dv3-small dv3-default" --obs pixels --steps 3 --set 'model.conv_dtype="float32"' --set 'model.dense_dtype="float32"' | head -4
    echo
    echo "## The model-free plug-in agents' update (bench-sac, 1 libtorch thread as train.threads)"
    echo
    "$bin/bench-sac" --preset cpu
    echo
    echo "## Acting forward pass alone (bench-act, act.threads)"
    echo
    "$bin/bench-act"
    echo
    echo "## Act over gRPC (python -m reswm_client.bench latency), with and without act.poll_us"
    .venv/bin/python -m reswm_client.bench latency --repeat 5
    .venv/bin/python -m reswm_client.bench latency --repeat 3 --set act.poll_us=0
    .venv/bin/python -m reswm_client.bench latency --repeat 3 --replay-log
    echo
    echo "## Throughput and client loop (python -m reswm_client.bench throughput / client-loop)"
    .venv/bin/python -m reswm_client.bench throughput
    .venv/bin/python -m reswm_client.bench client-loop
    echo
    echo "## Many envs from one process (python -m reswm_client.bench vector)"
    .venv/bin/python -m reswm_client.bench vector
    echo
    echo "## Replay (bench-replay)"
    echo
    "$bin/bench-replay"
    echo
    echo "The replay log on real frames (random actions), raw and zstd-compressed:"
    for task in cartpole-swingup walker-walk; do
        frames="/tmp/reswm-frames-$task.u8"
        .venv/bin/python -m reswm_client.bench frames --env "dmc/$task" --range-steps 2000 --out "$frames" >/dev/null 2>&1
        "$bin/bench-replay" --steps 1000 --frames "$frames" | tail -5
        rm -f "$frames"
    done
    echo
    echo "## Load test: 32 Rust clients, vector observations, trainer running (load-test)"
    echo
    "$bin/load-test" --clients 32 --preset cpu
} | tee "$out"
