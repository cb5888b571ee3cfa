#!/usr/bin/env bash
# Debian's libusb-1.0-0, which open3d's wheel links against. Installs it as root;
# otherwise says exactly what to run.
set -euo pipefail
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  exit 0
fi
if [ "$(id -u)" -eq 0 ]; then
  echo "installing libusb-1.0-0 (needed by open3d)"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
else
  echo "open3d needs Debian's libusb-1.0-0; run:  sudo apt-get install -y libusb-1.0-0" >&2
  exit 1
fi
