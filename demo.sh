#!/usr/bin/env bash
# Set up from scratch (first time) and run the whole job end to end: export a model (random weights,
# with a loud warning, where no pretrained weights can be had), make a sample video and photo, score,
# run, select, calibrate, detect, plot. Output goes to ./cookstate-demo (or the folder given).
set -euo pipefail
cd "$(dirname "$0")"
bash setup-dev.sh
. .venv/bin/activate
cookstate demo --out "${1:-cookstate-demo}"
