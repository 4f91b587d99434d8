#!/usr/bin/env bash
# Creates .venv (if missing) with everything the exporter, the tests and the benchmarks need.
# torch and torchvision are installed first and pinned: on the machines this project is developed on,
# pip takes exactly these from local files, where an unpinned resolve may fetch a multi-GB build.
# Where Debian's ROS 1 packages are installed (see docs/getting-started.md), the venv is made by Debian's own python3
# with --system-site-packages, the only interpreter that sees rospy, so the ROS tests run too.
# It also creates .venv-ros2 for the ROS 2 node's tests (tests/ros2): a plain CPython 3.11 venv (ROS 2's wheels are
# for 3.11, and share import names with Debian's ROS 1 messages, so they cannot live in .venv) with the ros2 extra.
# PYTHON_ROS2 names its interpreter (default: pyenv's 3.11, else python3.11 on the PATH; never with system site packages).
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
if [ -z "${PYTHON_ROS2:-}" ]; then
  PYTHON_ROS2=$(ls -d "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.11*/bin/python3 2>/dev/null | tail -n 1 || true)
  [ -n "$PYTHON_ROS2" ] || PYTHON_ROS2=$(command -v python3.11 || true)
fi
if [ -z "$PYTHON_ROS2" ]; then
  echo "setup-dev.sh: the ROS 2 tests need CPython 3.11 (ROS 2's wheels are built for it): set PYTHON_ROS2" >&2
  exit 1
fi
if [ ! -x .venv-ros2/bin/python ]; then
  "$PYTHON_ROS2" -m venv .venv-ros2
fi
.venv-ros2/bin/python -m pip install --quiet --upgrade pip
.venv-ros2/bin/python -m pip install --quiet ".[ros2,ros,dev]"
