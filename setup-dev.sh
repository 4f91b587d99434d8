#!/usr/bin/env bash
# Creates .venv (if missing) with everything the exporter, the tests and the benchmarks need.
# torch and torchvision are installed first and pinned: on the machines this project is developed on,
# pip takes exactly these from local files, where an unpinned resolve may fetch a multi-GB build.
# Where Debian's ROS 1 packages are installed (see docs/getting-started.md), the venv is made by Debian's own python3
# with --system-site-packages, the only interpreter that sees rospy, so the ROS tests run too.
set -euo pipefail
cd "$(dirname "$0")"
VENV_ARGS=()
if [ -z "${PYTHON:-}" ]; then
  PYTHON=python3
  if [ -x /usr/bin/python3 ] && /usr/bin/python3 -c "import rospy" 2>/dev/null; then
    PYTHON=/usr/bin/python3
    VENV_ARGS=(--system-site-packages)
  fi
fi
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv "${VENV_ARGS[@]}" .venv
fi
. .venv/bin/activate
python -m pip install --quiet --upgrade pip
python -m pip install --quiet "torch==${TORCH_VERSION:-2.14.1}" "torchvision==${TORCHVISION_VERSION:-0.29.1}"
# setuptools builds in build/ and keeps what an earlier build put there: a module moved or deleted since would be
# installed again beside its new place, so each install starts from an empty build/
rm -rf build
python -m pip install --quiet ".[export,plot,dev,ros,cluster,lab,docs]"
