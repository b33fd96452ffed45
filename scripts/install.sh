#!/usr/bin/env bash
# Installs dentdb and everything it needs into ./.venv (the one install step of README and CI).
set -euo pipefail
cd "$(dirname "$0")/.."

# System libraries that the Python wheels load: open3d needs libusb-1.0; the gmsh wheel needs
# a few GL/X client libraries even when run headless.
libs="libusb-1.0-0 libglu1-mesa libxcursor1 libxft2 libxinerama1"
missing=""
for lib in $libs; do
  dpkg -s "$lib" >/dev/null 2>&1 || missing="$missing $lib"
done
if [ -n "$missing" ]; then
  if [ "$(id -u)" = 0 ]; then apt_get="apt-get"; else apt_get="sudo apt-get"; fi
  echo "installing system libraries:$missing"
  $apt_get install -y -qq $missing >/dev/null 2>&1 || { $apt_get update -qq && $apt_get install -y -qq $missing; }
fi

python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e '.[test]'
.venv/bin/dentdb --version
