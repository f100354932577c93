#!/usr/bin/env bash
# Set up a fresh machine: Debian's OSMesa for headless rendering, a virtual environment, the package.
set -euo pipefail
VENV="${1:-.venv}"
if ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then
    if [ "$(id -u)" = "0" ]; then
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6 libgl1 libglu1-mesa >/dev/null
    else
        echo "libOSMesa is missing: run 'sudo apt-get install libosmesa6 libgl1 libglu1-mesa'" >&2
        exit 1
    fi
fi
PYTHON="${PYTHON:-$(command -v python3.11 || command -v python3)}"
[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q -e ".[test]"
