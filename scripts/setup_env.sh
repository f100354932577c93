#!/usr/bin/env bash
# Set up a fresh machine: Debian's OSMesa for headless rendering (and Chromium for the HTML report
# test), a virtual environment, the locked dependencies, the package.
#   bash scripts/setup_env.sh [VENV]        # default .venv
# Environment: PYTHON (interpreter, default python3.11), LOCK (lock file, default requirements.lock;
# LOCK=none installs from pyproject.toml's ranges instead), TORCH_INDEX_URL (an extra index for the
# CPU torch wheel the lock pins, torch==2.13.0+cpu, on a machine that does not have it on disk,
# e.g. PyTorch's CPU wheel index).
set -euo pipefail
VENV="${1:-.venv}"
LOCK="${LOCK:-requirements.lock}"
apt_install() {
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null
}
if ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then
    if [ "$(id -u)" = "0" ]; then
        apt_install libosmesa6 libgl1 libglu1-mesa
    else
        echo "libOSMesa is missing: run 'sudo apt-get install libosmesa6 libgl1 libglu1-mesa'" >&2
        exit 1
    fi
fi
# Headless Chromium renders out/demo/report.html in tests/test_report.py (skipped without it).
if ! command -v chromium >/dev/null 2>&1; then
    if [ "$(id -u)" = "0" ]; then
        apt_install chromium || echo "could not install chromium: the HTML report test will be skipped" >&2
    else
        echo "note: chromium is missing ('sudo apt-get install chromium'); the HTML report test will be skipped" >&2
    fi
fi
PYTHON="${PYTHON:-$(command -v python3.11 || command -v python3)}"
[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
if [ "$LOCK" != "none" ] && [ -f "$LOCK" ]; then
    # The exact versions of the lock (refresh it with 'make lock'), then the package without deps.
    "$VENV/bin/python" -m pip install -q -r "$LOCK" ${TORCH_INDEX_URL:+--extra-index-url "$TORCH_INDEX_URL"}
    "$VENV/bin/python" -m pip install -q --no-deps -e .
    # A dependency added to pyproject.toml but not yet to the lock: say so, and install it anyway.
    if ! "$VENV/bin/python" -m pip check >/dev/null 2>&1; then
        echo "warning: $LOCK does not satisfy pyproject.toml ($("$VENV/bin/python" -m pip check 2>&1 | head -3 | tr '\n' ' ')); run 'make lock'" >&2
        "$VENV/bin/python" -m pip install -q -e ".[test]" ${TORCH_INDEX_URL:+--extra-index-url "$TORCH_INDEX_URL"}
    fi
else
    "$VENV/bin/python" -m pip install -q -e ".[test]" ${TORCH_INDEX_URL:+--extra-index-url "$TORCH_INDEX_URL"}
fi
