#!/usr/bin/env bash
# Optional: Blender 5.0 as a Python module (PyPI's bpy, the `blender` extra of pyproject.toml) for
# benchmarks/blender5_roundtrip.py and the skipped-when-absent Blender test. bpy 5.0.1 pins
# numpy 1.26.4, so it gets its own virtual environment, .tools/venv-blender (git-ignored), rather
# than downgrading .venv's numpy. About 1 GB; Python 3.11 only.
set -euo pipefail
cd "$(dirname "$0")/.."
BPY=5.0.1
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
if ! .tools/venv-blender/bin/python -c "import bpy, sys; sys.exit(0 if bpy.app.version_string.startswith('${BPY%.*}') else 1)" 2>/dev/null; then
    echo "[setup_blender] installing bpy==$BPY into .tools/venv-blender"
    mkdir -p .tools
    "$PY" -m venv .tools/venv-blender
    .tools/venv-blender/bin/pip install -q "bpy==$BPY" OpenEXR
fi
echo "[setup_blender] ok: $(.tools/venv-blender/bin/python -c 'import bpy; print(bpy.app.version_string)')"
