#!/usr/bin/env bash
# Set up from scratch (first time) and run the tests: bash test.sh [pytest arguments]
set -euo pipefail
cd "$(dirname "$0")"
bash setup-dev.sh
. .venv/bin/activate
python -m pytest "$@"
