#!/usr/bin/env bash
# Debian packages sfm-densify needs: libusb-1.0-0 (open3d's wheel links against it) and,
# when a virtual environment has to be created, python3-venv. As root they are installed;
# otherwise the script stops and prints the one command to run.
# Usage: bash scripts/system-deps.sh [--venv]   (--venv: also check that python3 can make a venv)
set -euo pipefail
PYTHON="${PYTHON:-python3}"
need=()
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  need+=(libusb-1.0-0)
fi
if [ "${1:-}" = "--venv" ] && ! "$PYTHON" -c 'import ensurepip, venv' >/dev/null 2>&1; then
  # Debian's python3 ships venv without ensurepip unless python3-venv is installed
  ver="$("$PYTHON" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')"
  need+=("python${ver}-venv")
fi
[ ${#need[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null; then
  echo "installing ${need[*]}"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
else
  echo "sfm-densify needs Debian's ${need[*]}; run:  sudo apt-get install -y ${need[*]}" >&2
  exit 1
fi
