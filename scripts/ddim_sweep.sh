#!/usr/bin/env bash
# The DDIM sweep of one shipped policy through the node (lockstep, 50 test seeds by default):
# DDPM 100 as the reference, then DDIM at each step count with each timestep spacing, then one
# table of the scores (PushT: mean max coverage reward) with standard errors, and each DDIM row's
# paired difference to DDPM 100 over the same seeds.
#   scripts/ddim_sweep.sh [--params config/pusht_lowdim_mtdp.yaml] [--episodes 50]
#                         [--steps "10 20 40 60 80 100"] [--spacings "trailing leading"]
#                         [--out runs/ddim_sweep] [--sim-inference 0|S|measured]
# --sim-inference: as in scripts/eval_table.sh (default 0: load-independent, scripts/eval_lib.sh).
# Resumable: a run whose results file exists is not repeated.
set -euo pipefail
cd "$(dirname "$0")/.."
params=config/pusht_lowdim_mtdp.yaml episodes=50 steps="10 20 40 60 80 100"
spacings="trailing leading" out=runs/ddim_sweep
# shellcheck source=scripts/eval_lib.sh
. scripts/eval_lib.sh
while [ $# -gt 0 ]; do
  case $1 in
    --params) params=$2; shift 2 ;;
    --episodes) episodes=$2; shift 2 ;;
    --steps) steps=$2; shift 2 ;;
    --spacings) spacings=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    --sim-inference) export EVAL_SIM_INFERENCE=$2; shift 2 ;;
    *) echo "ddim_sweep.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
mkdir -p "$out"
eval_run "$out" ddpm100 "$episodes" "$params" --sampler ddpm --steps 100
for n in $steps; do
  for sp in $spacings; do
    eval_run "$out" "ddim${n}_${sp}" "$episodes" "$params" --sampler ddim --steps "$n" --spacing "$sp"
  done
done
eval_summary "$out" ddpm100
