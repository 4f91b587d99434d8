#!/usr/bin/env bash
# The checks that need no model, in seconds: ruff's lint and format check over the repository, mypy over cli/,
# runtime/, export/ and lab/, and import-linter's contracts (the layers, no cycles, no torch, ROS or Ray outside
# their places; all in pyproject.toml). Uses .venv's pinned tools (the dev extra); run after setup-dev.sh (or
# test.sh). Stops at the first tool that finds something.
set -euo pipefail
cd "$(dirname "$0")"
if [ ! -x .venv/bin/ruff ] || [ ! -x .venv/bin/mypy ] || [ ! -x .venv/bin/lint-imports ]; then
  echo "lint.sh: .venv has no ruff, mypy or lint-imports; run bash setup-dev.sh first" >&2
  exit 2
fi
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/mypy
# import-linter reads a package as Python imports it: the source tree laid out as the installed `cookstate` (each
# top-level folder its sub-package, as pyproject.toml maps them), so what is checked is this tree, not .venv's copy.
tree=$(mktemp -d)
trap 'rm -rf "$tree"' EXIT
for folder in cli runtime export lab plot embeddings; do
  find "$folder" -name '*.py' -not -path '*/__pycache__/*' -exec install -D -m 644 {} "$tree/cookstate/{}" \;
done
touch "$tree/cookstate/__init__.py"
(cd "$tree" && PYTHONPATH="$tree" "$OLDPWD/.venv/bin/lint-imports" --no-cache "$OLDPWD/pyproject.toml")
