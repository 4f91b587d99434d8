#!/usr/bin/env bash
# Set up from scratch (first time) and run the tests: bash test.sh [pytest arguments]
# With no arguments: the main suite in .venv (in two processes), then the ROS 2 node's tests (tests/ros2) in
# .venv-ros2, the venv of ROS 2's wheels (tests/conftest.py leaves them out of the main suite). Arguments go to the
# main suite, in one process; where the first names tests/ros2 (`bash test.sh tests/ros2 -k signal`), to the ROS 2
# tests alone.
set -euo pipefail
cd "$(dirname "$0")"
bash setup-dev.sh
if [[ "${1:-}" == tests/ros2* ]]; then
  exec .venv-ros2/bin/python -m pytest "$@"
fi
. .venv/bin/activate
if [ $# -gt 0 ]; then
  exec python -m pytest "$@"
fi
# The whole suite in two processes (pytest-xdist), a file to each at a time: alone it keeps one core ~77 % busy
# (much of it waits on nodes, clusters, browsers and timers), and two took it from 9.3 to 6.2 min on 2 cores.
# --dist loadfile keeps a file's tests in one process, in order: the Ray tests' module cluster, and `--ray auto`
# (the cluster started last on this machine), are one file's.
python -m pytest -n 2 --dist loadfile
.venv-ros2/bin/python -m pytest tests/ros2
