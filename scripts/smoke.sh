#!/usr/bin/env bash
# A real sweep of a few short episodes on real LIBERO scenes, then its report.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
OUT=$(mktemp -d)/smoke
"$BIN/bench" run --policy random --suite libero_spatial --seeds 2 --tasks 0 \
  --episodes-per-task 2 --max-steps 30 --out "$OUT" --quiet
"$BIN/bench" report "$OUT" --detail
