#!/usr/bin/env bash
# Set up a virtual environment from the project's own files and run the demo (arguments pass through).
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3}"
source scripts/venv.sh
ensure_venv
.venv/bin/python -m pip install --quiet --disable-pip-version-check -e .
exec .venv/bin/mifly demo "$@"
