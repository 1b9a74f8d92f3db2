#!/usr/bin/env bash
# Set up everything doughbuild needs on a fresh Debian-like machine, idempotently:
# system packages, a Python 3.11 virtual environment in .venv, torch (CPU), and the project.
set -euo pipefail
cd "$(dirname "$0")"

SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo"
# open3d needs libusb at import time (shared/NOTES.md); the report's browser test needs
# Debian's chromium and its driver.
need=""
ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0 || need="$need libusb-1.0-0"
command -v chromium >/dev/null || need="$need chromium"
command -v chromedriver >/dev/null || need="$need chromium-driver"
if [ -n "$need" ]; then
  $SUDO apt-get install -y -q $need >/dev/null 2>&1 || { $SUDO apt-get update -q >/dev/null && $SUDO apt-get install -y -q $need >/dev/null; }
fi

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
[ -x .venv/bin/python ] || "$PY" -m venv .venv
. .venv/bin/activate
python -m pip install -q --upgrade pip >/dev/null
# torch==2.13.0 first: it is the CPU build on disk; an open range would download a CUDA build.
python -c "import torch" 2>/dev/null || python -m pip install -q "torch==2.13.0"
python -m pip install -q -e ".[all]"
