#!/usr/bin/env bash
# Optional: the web check (benchmarks/web_roundtrip.py and its skipped-when-absent test): Debian's
# chromium and npm's three (pinned) in .tools/ (git-ignored).
set -euo pipefail
cd "$(dirname "$0")/.."
THREE=0.187.0
if ! command -v chromium >/dev/null; then
    if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
    echo "[setup_web] installing chromium (apt-get)"
    $SUDO apt-get update -qq
    $SUDO apt-get install -y -qq chromium >/dev/null
fi
if ! grep -qs "\"version\": \"$THREE\"" .tools/node_modules/three/package.json; then
    echo "[setup_web] installing three@$THREE into .tools/"
    mkdir -p .tools
    npm install --silent --no-audit --no-fund --prefix .tools "three@$THREE" >/dev/null
fi
echo "[setup_web] ok"
