#!/usr/bin/env bash
# One idempotent setup step used by every entry point (README, Makefile, CI).
#   1. Debian's libllvm19 (Dr.Jit's LLVM backend aborts on the LLVM 14/15 the machine ships);
#   2. .venv with the CPU build of torch pinned first (a looser range pulls a multi-GB CUDA build);
#   3. the package in editable mode, with its test extras;
#   4. npm's gltf-validator in .tools/ when npm is present (the glTF export test).
set -euo pipefail
cd "$(dirname "$0")/.."

if ! ldconfig -p 2>/dev/null | grep -q 'libLLVM.so.19\|libLLVM-19'; then
    if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
    echo "[setup] installing libllvm19"
    $SUDO apt-get update -qq
    $SUDO apt-get install -y -qq libllvm19 >/dev/null
fi

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
if [ ! -x .venv/bin/python ]; then
    echo "[setup] creating .venv"
    "$PY" -m venv .venv
fi
if ! .venv/bin/python -c "import torch, sys; sys.exit(0 if torch.__version__.startswith('2.13.0') else 1)" 2>/dev/null; then
    echo "[setup] installing torch==2.13.0 (CPU)"
    .venv/bin/pip install -q torch==2.13.0
fi
if ! .venv/bin/python -c "import mi_svbrdf, pytest, xdist, nbclient, ray" 2>/dev/null || [ pyproject.toml -nt .venv/.mi_svbrdf_installed ]; then
    echo "[setup] installing mi_svbrdf (editable)"
    .venv/bin/pip install -q -e '.[test]'
    touch .venv/.mi_svbrdf_installed
fi
# Khronos' glTF-Validator (npm), for the export tests; project-local in .tools/ (git-ignored)
GLTF_VALIDATOR=2.0.0-dev.3.10
if command -v npm >/dev/null && ! grep -qs "\"version\": \"$GLTF_VALIDATOR\"" .tools/node_modules/gltf-validator/package.json; then
    echo "[setup] installing gltf-validator@$GLTF_VALIDATOR into .tools/"
    mkdir -p .tools
    npm install --silent --no-audit --no-fund --prefix .tools "gltf-validator@$GLTF_VALIDATOR" >/dev/null \
        || echo "[setup] warning: npm could not install gltf-validator; its test will be skipped" >&2
fi
echo "[setup] ok"
