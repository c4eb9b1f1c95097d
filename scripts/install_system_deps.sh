#!/usr/bin/env bash
# System libraries the Python wheels need but do not ship: open3d loads libusb-1.0 at import.
set -euo pipefail
SUDO=""
if [ "$(id -u)" != "0" ]; then SUDO="sudo"; fi
if ! ldconfig -p | grep -q libusb-1.0.so.0; then
  echo "installing libusb-1.0-0 (needed by open3d)"
  $SUDO apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || { $SUDO apt-get update -q >/dev/null && $SUDO apt-get install -y -q libusb-1.0-0 >/dev/null; }
fi
