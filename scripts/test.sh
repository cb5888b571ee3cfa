#!/usr/bin/env bash
# Install the test extras (and libusb for open3d) and run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/system-deps.sh
python3 -m pip install -q -e ".[test]"
python3 -m pytest -q "$@"
