#!/usr/bin/env bash
# Set up a virtual environment from the project's own files and run the whole test suite.
# pytest exit code 5 ("no tests collected") is a failure here.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3}"
source scripts/venv.sh
ensure_venv
.venv/bin/python -m pip install --quiet --disable-pip-version-check -e '.[test]'
# MicroPython's WebAssembly port (npm) lets tests run the anchor firmware under real MicroPython. Best effort: where
# node/npm or the registry are missing, that one test module skips and says why.
WASM_PKG="@micropython/micropython-webassembly-pyscript@1.27.0"
WASM_DIR="$PWD/.cache/micropython-wasm/node_modules/@micropython/micropython-webassembly-pyscript"
if [ -z "${MIFLY_MICROPYTHON_WASM:-}" ] && command -v node >/dev/null && command -v npm >/dev/null; then
  [ -f "$WASM_DIR/micropython.mjs" ] || npm install --silent --no-audit --no-fund \
      --prefix "$PWD/.cache/micropython-wasm" "$WASM_PKG" >/dev/null 2>&1 || true
  if [ -f "$WASM_DIR/micropython.mjs" ]; then export MIFLY_MICROPYTHON_WASM="$WASM_DIR"; fi
fi
set +e
.venv/bin/python -m pytest -q "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then echo "pytest collected no tests: failing" >&2; exit 1; fi
exit "$rc"
