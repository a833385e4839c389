#!/usr/bin/env bash
# Creates .venv/ in the repo root when missing and installs what is missing into it.
# System packages (libusb for open3d, EGL for Drake's VTK renderer) are installed when root.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=.venv
STAMP=$VENV/.installed
need_sys=()
for lib in libusb-1.0.so.0 libEGL.so.1 libGL.so.1 libgomp.so.1; do
    ldconfig -p 2>/dev/null | grep -q "$lib" || need_sys+=("$lib")
done
if [ ${#need_sys[@]} -gt 0 ]; then
    if [ "$(id -u)" = 0 ]; then
        echo "[bootstrap] installing system libraries: ${need_sys[*]}"
        export DEBIAN_FRONTEND=noninteractive
        apt-get update -qq
        apt-get install -y -qq libusb-1.0-0 libegl1 libgl1 libgomp1 >/dev/null
    else
        echo "[bootstrap] missing system libraries (${need_sys[*]}); run as root or: sudo apt-get install libusb-1.0-0 libegl1 libgl1 libgomp1" >&2
        exit 1
    fi
fi
if [ ! -x $VENV/bin/python ]; then
    echo "[bootstrap] creating $VENV"
    python3.11 -m venv $VENV
fi
if [ ! -f $STAMP ] || [ pyproject.toml -nt $STAMP ]; then
    echo "[bootstrap] installing dependencies into $VENV (first run takes a few minutes)"
    $VENV/bin/python -m pip install -q --upgrade pip
    # torch first, by exact version: a looser request pulls a multi-GB CUDA build.
    $VENV/bin/python -m pip install -q torch==2.13.0
    $VENV/bin/python -m pip install -q -e ".[test]"
    touch $STAMP
fi
