#!/usr/bin/env bash
# Install sfm-densify into a virtual environment (the active one, or ./.venv), then build
# and densify the embedded example.
# Usage: bash scripts/install.sh [EXAMPLE_OUT_DIR]   (default: ./sfm-densify-example)
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/venv.sh
"$PY" -m pip install -q .
"$VENV/bin/sfm-densify" example "${1:-sfm-densify-example}"
if [ "$VENV" = "$PWD/.venv" ]; then
  echo
  echo "installed into $VENV; to use sfm-densify in this shell:  . .venv/bin/activate"
fi
