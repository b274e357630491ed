#!/usr/bin/env bash
# Open3D 0.20 needs the system library libusb-1.0 to import. Install it when we are root,
# otherwise print the exact command for the user.
set -euo pipefail
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  exit 0
fi
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "installing libusb-1.0-0 (needed by Open3D) with apt-get"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0
else
  echo "Open3D needs libusb-1.0-0; install it with:  sudo apt-get install -y libusb-1.0-0" >&2
  exit 1
fi
