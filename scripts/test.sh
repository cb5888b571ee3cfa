#!/usr/bin/env bash
# Install the package with its test extras into a virtual environment (the active one, or
# ./.venv) and run the whole test suite. Arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/venv.sh
"$PY" -m pip install -q -e ".[test]"
"$PY" -m pytest -q "$@"
