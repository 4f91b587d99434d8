#!/usr/bin/env bash
# The checks that need no model, in seconds: ruff's lint and format check over the repository, and mypy over
# runtime/, export/ and lab/ (configured in pyproject.toml). Uses .venv's pinned tools (the dev extra); run after
# setup-dev.sh (or test.sh). Stops at the first tool that finds something.
set -euo pipefail
cd "$(dirname "$0")"
if [ ! -x .venv/bin/ruff ] || [ ! -x .venv/bin/mypy ]; then
  echo "lint.sh: .venv has no ruff or mypy; run bash setup-dev.sh first" >&2
  exit 2
fi
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/mypy
