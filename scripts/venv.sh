# Sourced by install.sh and test.sh: sets VENV and PY to the virtual environment to use.
# An active one ($VIRTUAL_ENV) is used as it is; otherwise ./.venv is created (or reused),
# because a system Python such as Debian 12's /usr/bin/python3 refuses `pip install`
# (PEP 668). $PYTHON picks the interpreter that creates it (default: python3).
PYTHON="${PYTHON:-python3}"
if [ -n "${VIRTUAL_ENV:-}" ] && [ -x "$VIRTUAL_ENV/bin/python" ]; then
  VENV="$VIRTUAL_ENV"
  bash scripts/system-deps.sh
else
  VENV="$PWD/.venv"
  bash scripts/system-deps.sh --venv
  if ! "$VENV/bin/python" -m pip --version >/dev/null 2>&1; then
    rm -rf "$VENV"
    echo "creating the virtual environment $VENV with $("$PYTHON" --version 2>&1)"
    "$PYTHON" -m venv "$VENV"
  fi
fi
PY="$VENV/bin/python"
export VIRTUAL_ENV="$VENV"
export PATH="$VENV/bin:$PATH"
