#!/usr/bin/env bash
# Idempotent set-up. Safe to run again at any time; fast when nothing changed.
#
#   ~/.cache/reswm/deps-<hash>  every pinned package of requirements.txt, torch with
#                               its libtorch among them (~5 GB), shared by all clones
#                               on this machine and named by the file's hash
#   .deps                       link to that folder (libtorch for the Rust build)
#   .venv                       this clone's own light venv: sees the shared packages,
#                               holds reswm-envs and reswm-client installed editable
#   target/release/agent-server the server
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

python=${PYTHON:-python3}
pyver=$("$python" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
if [ "$pyver" != "3.11" ]; then
    echo "setup: need CPython 3.11 (the pins and .cargo/config.toml assume it), got $pyver" >&2
    exit 1
fi
hash=$(sha256sum requirements.txt | cut -c1-16)
cache="${RESWM_CACHE:-$HOME/.cache/reswm}"
deps="$cache/deps-$hash"

if [ ! -f "$deps/.complete" ]; then
    echo "setup: installing the pinned packages into $deps (torch is large: minutes the first time)"
    rm -rf "$deps"
    mkdir -p "$cache"
    "$python" -m venv "$deps"
    "$deps/bin/python" -m pip install -q --upgrade pip==26.3
    "$deps/bin/python" -m pip install -q -r requirements.txt
    touch "$deps/.complete"
fi
ln -sfn "$deps" .deps

site=".venv/lib/python$pyver/site-packages"
if [ ! -f "$site/_reswm_deps.pth" ] || ! grep -qF "$deps/" "$site/_reswm_deps.pth"; then
    rm -rf .venv
    "$python" -m venv --without-pip .venv
    echo "import site; site.addsitedir('$deps/lib/python$pyver/site-packages')" > "$site/_reswm_deps.pth"
fi

# The stubs are build output, made from proto/ at every set-up.
.venv/bin/python py-client/gen_proto.py
# Installed, and from this clone (not another one on the machine)?
if ! .venv/bin/python -c "import sys, reswm_envs, reswm_client.client as c
assert all(m.__file__.startswith(sys.argv[1]) for m in (reswm_envs, c))" "$root" 2>/dev/null; then
    "$deps/bin/python" -m pip --python .venv/bin/python install -q --no-deps --no-build-isolation -e envs -e py-client
fi

# The CLIs of the pinned Ray and TensorBoard, run by this venv's Python: a `ray start`
# from here gives its workers this venv, where reswm_client and reswm_envs import.
for tool in "ray ray.scripts.scripts" "tensorboard tensorboard.main"; do
    set -- $tool
    printf '#!/bin/sh\nexec "%s/.venv/bin/python" -m %s "$@"\n' "$root" "$2" > ".venv/bin/$1"
    chmod +x ".venv/bin/$1"
done

echo "setup: building agent-server (release)"
cargo build -p agent-server --release --quiet
echo "setup: ready"
