# Shared by scripts/demo.sh and scripts/test.sh (source it, then call ensure_venv from the repository root).
# Creates .venv with "$PY" (default python3) unless a working one exists. A half-created .venv — an interrupted
# `python -m venv`, or one made without pip (Debian's python3 without python3-venv/ensurepip) — is detected and
# rebuilt instead of failing every later run until someone deletes it.

ensure_venv() {
  local py="${PY:-python3}"
  if [ -x .venv/bin/python ] && .venv/bin/python -m pip --version >/dev/null 2>&1; then
    return 0
  fi
  if [ -e .venv ]; then
    if [ ! -x .venv/bin/python ]; then
      echo "scripts: .venv exists but has no working python; rebuilding it" >&2
    else
      echo "scripts: .venv has no pip (half-created); rebuilding it" >&2
    fi
    rm -rf .venv
  fi
  if ! "$py" -m venv .venv; then
    echo "scripts: '$py -m venv .venv' failed; install your Python's venv module (e.g. apt install python3-venv)" \
         "or set PYTHON to another interpreter" >&2
    rm -rf .venv
    return 1
  fi
  if ! .venv/bin/python -m pip --version >/dev/null 2>&1; then
    echo "scripts: the new .venv has no pip: install your Python's ensurepip/venv support (python3-venv)" >&2
    rm -rf .venv
    return 1
  fi
}
