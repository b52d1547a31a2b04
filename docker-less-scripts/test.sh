#!/usr/bin/env bash
# Sets up if needed, then the style checks (rustfmt, clippy, ruff), the Rust tests, a
# short load test and the end-to-end pytest suite. Extra arguments go to pytest
# (e.g. -k two_clients).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash docker-less-scripts/setup.sh
echo "== style: cargo fmt --check, cargo clippy -D warnings, ruff"
cargo fmt --all --check
cargo clippy --release --quiet --workspace --all-targets -- -D warnings
.deps/bin/ruff check --config py-client/pyproject.toml py-client envs tests
echo "== cargo run -p agent-server -- --help (the README's entry point)"
cargo run --release --quiet -p agent-server -- --help > /dev/null
echo "== cargo test"
cargo test --workspace --release
echo "== load-test (8 clients, tiny): counts and episode order under concurrency"
cargo run --release --quiet -p reswm-bench --bin load-test -- --clients 8 --steps 300 --preset tiny
echo "== pytest"
.venv/bin/python -m pytest tests "$@"
