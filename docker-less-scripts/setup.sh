#!/usr/bin/env bash
# Idempotent set-up: the pinned venv (outside the clone, shared by every clone on
# this machine and named by the hash of requirements.txt), the Python packages
# installed editable, the gRPC stubs generated, the server built.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

python=${PYTHON:-python3}
hash=$(sha256sum requirements.txt | cut -c1-16)
cache="${RESWM_CACHE:-$HOME/.cache/reswm}"
venv="$cache/venv-$hash"

if [ ! -f "$venv/.complete" ]; then
    echo "setup: building venv $venv (torch is large: a few minutes the first time)"
    rm -rf "$venv"
    mkdir -p "$cache"
    "$python" -m venv "$venv"
    "$venv/bin/pip" install -q --upgrade pip==26.3
    "$venv/bin/pip" install -q -r requirements.txt
    touch "$venv/.complete"
fi
ln -sfn "$venv" .venv

# Stubs are generated from proto/ at every set-up (they are build output, not source).
.venv/bin/python py-client/gen_proto.py
if ! .venv/bin/python -c "import reswm_envs, reswm_client" 2>/dev/null; then
    .venv/bin/pip install -q --no-deps --no-build-isolation -e envs -e py-client
fi

echo "setup: building agent-server"
cargo build -p agent-server --release --quiet
echo "setup: done (venv: $venv)"
