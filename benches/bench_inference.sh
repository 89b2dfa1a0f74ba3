#!/usr/bin/env bash
# Inference benchmark of every model family at the paper's image config (batch 1, CPU): kept as
# a name for benches/compare.sh, the one entry point, which runs ours (`mtdp bench --json`) and
# the PyTorch side (benches/torch_reference.py, when a torch venv is there) in the same run and
# prints them side by side.
#   benches/bench_inference.sh [runs] [compare.sh options...]
set -euo pipefail
here=$(dirname "$0")
if [[ ${1:-} =~ ^[0-9]+$ ]]; then
  runs=$1
  shift
  exec "$here/compare.sh" --runs "$runs" "$@"
fi
exec "$here/compare.sh" "$@"
