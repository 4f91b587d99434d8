#!/usr/bin/env bash
# Set up from scratch (first time) and run the tests: bash test.sh [pytest arguments]
# With no arguments: the main suite in .venv, then the ROS 2 node's tests (tests/ros2) in .venv-ros2, the venv of
# ROS 2's wheels (tests/conftest.py leaves them out of the main suite). Arguments go to the main suite; where the
# first names tests/ros2 (`bash test.sh tests/ros2 -k signal`), to the ROS 2 tests alone.
set -euo pipefail
cd "$(dirname "$0")"
bash setup-dev.sh
if [[ "${1:-}" == tests/ros2* ]]; then
  exec .venv-ros2/bin/python -m pytest "$@"
fi
. .venv/bin/activate
python -m pytest "$@"
if [ $# -eq 0 ]; then
  .venv-ros2/bin/python -m pytest tests/ros2
fi
