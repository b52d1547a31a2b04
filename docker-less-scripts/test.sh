#!/usr/bin/env bash
# Sets up if needed, then runs the Rust unit tests and the end-to-end pytest suite.
# Extra arguments go to pytest (e.g. -k two_clients).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash docker-less-scripts/setup.sh
echo "== cargo run -p agent-server -- --help (the README's entry point)"
cargo run --release --quiet -p agent-server -- --help > /dev/null
echo "== cargo test"
cargo test -p agent-server --release
echo "== load-test (8 clients, tiny): counts and episode order under concurrency"
cargo run --release --quiet -p agent-server --bin load-test -- --clients 8 --steps 300 --preset tiny
echo "== pytest"
.venv/bin/python -m pytest tests "$@"
