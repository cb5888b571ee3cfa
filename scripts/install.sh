#!/usr/bin/env bash
# Install sfm-densify (and libusb for open3d), then build and densify the embedded example.
# Usage: bash scripts/install.sh [EXAMPLE_OUT_DIR]   (default: ./sfm-densify-example)
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/system-deps.sh
python3 -m pip install -q .
sfm-densify example "${1:-sfm-densify-example}"
