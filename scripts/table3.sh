#!/usr/bin/env bash
# Table III of the paper (the Modulated Attention ablation) on PushT low-dim: trains MTDP with
# each variant's config (config/train/pusht_lowdim_mtdp_<variant>.yaml: the shipped MTDP config
# with only the variant changed), evaluates each run's final checkpoint over the test seeds
# through the node (scripts/eval_lib.sh's load-independent lockstep protocol), and prints the
# table with the paired difference of each variant to m_self_attention.
#   scripts/table3.sh [--episodes 50] [--out runs/eval_table3]
#                     [--variants "m_cross_attention dit_self_attention dit_cross_attention"]
#                     [--train-only] [--mtdp BIN] [--node BIN]
# m_self_attention is the shipped checkpoint (checkpoints/pusht_lowdim_mtdp.safetensors, trained
# by config/train/pusht_lowdim_mtdp.yaml); it is evaluated like the others unless its results
# file is already under --out.
# Resumable: a training that finished (runs/<name>/done) is not run again, an interrupted one
# continues with --resume; an evaluation whose results file exists under --out is skipped.
# --mtdp / --node: the binaries to use (default target/release/*), e.g. copies that a rebuild
# beside a long run does not replace.
set -euo pipefail
cd "$(dirname "$0")/.."
episodes=50 out=runs/eval_table3 train_only=0
variants="m_cross_attention dit_self_attention dit_cross_attention"
mtdp=target/release/mtdp node=target/release/mtdp_node
# shellcheck source=scripts/eval_lib.sh
. scripts/eval_lib.sh
while [ $# -gt 0 ]; do
  case $1 in
    --episodes) episodes=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    --variants) variants=$2; shift 2 ;;
    --train-only) train_only=1; shift ;;
    --mtdp) mtdp=$2; shift 2 ;;
    --node) node=$2; shift 2 ;;
    *) echo "table3.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
[ -x "$mtdp" ] && [ -x "$node" ] || { echo "table3.sh: $mtdp or $node is missing: run make setup" >&2; exit 2; }
mkdir -p "$out"
params=config/pusht_lowdim_mtdp.yaml

# train VARIANT: runs/<name>/latest.safetensors once the whole budget is trained.
train() { train_run "config/train/pusht_lowdim_mtdp_$1.yaml" "runs/pusht_lowdim_mtdp_$1" "$mtdp"; }

# Each variant is evaluated as soon as it is trained, so an interrupted run leaves whole rows.
[ "$train_only" = 1 ] || eval_run "$out" m_self_attention "$episodes" "$params" --node "$node" || true
for v in $variants; do
  [ "$v" = m_self_attention ] && continue
  train "$v" || continue
  [ "$train_only" = 1 ] && continue
  eval_run "$out" "$v" "$episodes" "$params" --node "$node" \
    --checkpoint "runs/pusht_lowdim_mtdp_$v/latest.safetensors" || true
done
[ "$train_only" = 1 ] || eval_summary "$out" m_self_attention
