#!/usr/bin/env bash
# Creates .venv (if missing) with everything the exporter, the tests and the benchmarks need.
# torch and torchvision are installed first and pinned: on the machines this project is developed on,
# pip takes exactly these from local files, where an unpinned resolve may fetch a multi-GB build.
set -euo pipefail
cd "$(dirname "$0")"
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
. .venv/bin/activate
python -m pip install --quiet --upgrade pip
python -m pip install --quiet "torch==${TORCH_VERSION:-2.14.1}" "torchvision==${TORCHVISION_VERSION:-0.29.1}"
python -m pip install --quiet ".[export,plot,dev]"
