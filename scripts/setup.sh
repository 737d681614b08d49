#!/usr/bin/env bash
# Set up Telescale on a fresh machine: system packages, then a virtual environment in .venv with
# the project installed (editable) and its test tools. Safe to run again; it only adds what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
command -v ip >/dev/null 2>&1 || need_apt+=(iproute2)   # network namespaces for the across-machines test
command -v npm >/dev/null 2>&1 || need_apt+=(nodejs npm)  # the independent MCAP reader in the interop test
# offscreen OpenGL for the psm-mujoco endoscope camera: EGL over Mesa's software rasteriser
if command -v dpkg-query >/dev/null 2>&1; then
    for pkg in libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0; do
        dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "ok installed" || need_apt+=("$pkg")
    done
fi
if ((${#need_apt[@]})); then
    if [ "$(id -u)" -eq 0 ]; then
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}"
    else
        echo "setup: please install ${need_apt[*]} (needs root)" >&2
    fi
fi

python3 -c 'import sys; sys.exit(sys.version_info < (3, 11))' || { echo "setup: Python >= 3.11 required" >&2; exit 1; }
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e '.[test]'
# the independent MCAP reader (@mcap/core) that tests/bridges/test_recording_interop.py runs
if command -v npm >/dev/null 2>&1; then
    # not fatal (e.g. offline): everything else works, and the interop test says what is missing
    npm ci --prefix tests/interop --no-audit --no-fund --loglevel=error >/dev/null ||
        echo "setup: 'npm ci' in tests/interop failed: the MCAP interoperability test will fail (rerun setup online)" >&2
else
    echo "setup: npm not found: the MCAP interoperability test will fail (install nodejs and npm)" >&2
fi
