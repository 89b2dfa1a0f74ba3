#!/usr/bin/env bash
# Re-evaluates every shipped checkpoint through the node: each parameter file of config/ whose
# checkpoint is in checkpoints/ runs `scripts/demo.sh --lockstep` over the test seeds
# (100000 + i), then one table of all results (docs/results.md explains the columns).
#   scripts/eval_table.sh [--episodes 50] [--out runs/eval_table] [--only "pusht_lowdim_mtdp mudp"]
#                         [--spacing leading|trailing] [--sim-inference 0|S|measured]
# --only: run the parameter files whose name contains one of these words.
# --spacing: also run each DDIM file (the "-I" rows) with this timestep spacing, as
#   <name>_<spacing> (the paper's -I rows use diffusers' `leading`; `trailing` is the
#   schedule-consistent one).
# --sim-inference: the inference time the node's schedule assumes in sim time (default 0, the
#   load-independent protocol of scripts/eval_lib.sh; `measured`: the real-time schedule).
# Resumable: a parameter file whose results file exists under --out is not run again.
set -euo pipefail
cd "$(dirname "$0")/.."
episodes=50 out=runs/eval_table only="" spacing=""
# shellcheck source=scripts/eval_lib.sh
. scripts/eval_lib.sh
while [ $# -gt 0 ]; do
  case $1 in
    --episodes) episodes=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    --only) only=$2; shift 2 ;;
    --spacing) spacing=$2; shift 2 ;;
    --sim-inference) export EVAL_SIM_INFERENCE=$2; shift 2 ;;
    *) echo "eval_table.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
mkdir -p "$out"
# The checkpoint a parameter file names (the `checkpoint:` line under ros__parameters).
checkpoint_of() { sed -n 's/^ *checkpoint: *//p' "$1" | head -n 1; }
sampler_of() { sed -n 's/^ *sampler: *//p' "$1" | head -n 1; }
# The bridge arguments of each parameter file (its task, and the simulator config that renders
# what its checkpoint was trained on); a file not listed here runs as PushT low-dim.
bridge_args() {
  case $1 in
    pusht_image_*) echo "--obs image" ;;
    robosuite_lift_*) echo "--task lift --sim-config config/sim/lift_64.yaml" ;;
    robosuite_*_lowdim_*) t=${1#robosuite_}; t=${t%%_lowdim_*}; echo "--task $t --sim-config config/sim/${t}_lowdim.yaml" ;;
    robosuite_*) echo "--task $(echo "${1#robosuite_}" | sed -E 's/_(image_)?(mtdp|mudp|dp_unet|dp_transformer|dp_dit)(_[a-z0-9]+)?$//')" ;;
  esac
}
for params in config/*.yaml; do
  name=$(basename "$params" .yaml)
  ckpt=$(checkpoint_of "$params")
  [ -f "$ckpt" ] || continue
  if [ -n "$only" ]; then
    keep=0
    for w in $only; do case $name in *"$w"*) keep=1 ;; esac; done
    [ $keep = 1 ] || continue
  fi
  read -r -a args <<< "$(bridge_args "$name")"
  eval_run "$out" "$name" "$episodes" "$params" "${args[@]}" || true
  if [ -n "$spacing" ] && [ "$(sampler_of "$params")" = ddim ]; then
    eval_run "$out" "${name}_${spacing}" "$episodes" "$params" "${args[@]}" --spacing "$spacing" || true
  fi
done
eval_summary "$out"
