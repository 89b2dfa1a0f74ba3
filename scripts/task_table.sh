#!/usr/bin/env bash
# One robosuite task's column of Tables I, II and III from low-dim state: trains each cell's
# config (config/train/<task>_lowdim_<cell>.yaml, equal data, budget and seed within the task),
# evaluates each run's final checkpoint over the test seeds through the node
# (scripts/eval_lib.sh's load-independent lockstep protocol, node parameters
# config/robosuite_<task>_lowdim_mtdp.yaml with the run's checkpoint, bridge
# config/sim/<task>_lowdim.yaml), the "-I" rows (DDIM 60, `leading` and `trailing`) of the MTDP
# and MUDP cells, and prints the table with each row's paired difference to MTDP.
#   scripts/task_table.sh --task square [--cells "mtdp dp_transformer ..."] [--episodes 50]
#                         [--out runs/eval_<task>] [--no-ddim] [--train-only | --eval-only]
#                         [--mtdp BIN] [--node BIN]
# Cells (default: every config/train/<task>_lowdim_*.yaml, MTDP first): mtdp, dp_transformer,
# dp_dit, dp_unet, mudp, mtdp_<variant> (Table III).
# Data: python -m sim_bridge_py collect --task <task> --episodes 200 --no-images
#         --out data/<task>_expert_200_lowdim.hdf5
# --train-only / --eval-only: only train / only evaluate the cells trained so far (the two can
# run side by side: one process training the cells in turn, the other evaluating each when done).
# Resumable: a finished training (runs/<task>_lowdim_<cell>/done) is not run again, an
# interrupted one continues with --resume; an evaluation whose results file exists is skipped.
# --mtdp / --node: the binaries to use (default target/release/*), e.g. copies that a rebuild
# beside a long run does not replace.
set -euo pipefail
cd "$(dirname "$0")/.."
task="" cells="" episodes=50 out="" ddim=1 train_only=0 eval_only=0
mtdp=target/release/mtdp node=target/release/mtdp_node
# shellcheck source=scripts/eval_lib.sh
. scripts/eval_lib.sh
while [ $# -gt 0 ]; do
  case $1 in
    --task) task=$2; shift 2 ;;
    --cells) cells=$2; shift 2 ;;
    --episodes) episodes=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    --no-ddim) ddim=0; shift ;;
    --train-only) train_only=1; shift ;;
    --eval-only) eval_only=1; shift ;;
    --mtdp) mtdp=$2; shift 2 ;;
    --node) node=$2; shift 2 ;;
    *) echo "task_table.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
[ -n "$task" ] || { echo "task_table.sh: --task is required (square, can, ...)" >&2; exit 2; }
[ -x "$mtdp" ] && [ -x "$node" ] || { echo "task_table.sh: $mtdp or $node is missing: run make setup" >&2; exit 2; }
out=${out:-runs/eval_$task}
params=config/robosuite_${task}_lowdim_mtdp.yaml
sim=config/sim/${task}_lowdim.yaml
for f in "$params" "$sim"; do
  [ -f "$f" ] || { echo "task_table.sh: $f is missing" >&2; exit 2; }
done
if [ -z "$cells" ]; then
  cells=mtdp
  for cfg in config/train/"${task}"_lowdim_*.yaml; do
    c=$(basename "$cfg" .yaml)
    c=${c#"${task}"_lowdim_}
    [ "$c" = mtdp ] || cells="$cells $c"
  done
fi
mkdir -p "$out"

# Each cell is evaluated as soon as it is trained, so an interrupted run leaves whole rows.
for c in $cells; do
  run=runs/${task}_lowdim_$c
  if [ "$eval_only" = 1 ]; then
    [ -f "$run/done" ] || { echo "eval: $c not trained yet ($run)"; continue; }
  else
    train_run "config/train/${task}_lowdim_$c.yaml" "$run" "$mtdp" || continue
  fi
  [ "$train_only" = 1 ] && continue
  ev=(--task "$task" --sim-config "$sim" --node "$node" --checkpoint "$run/latest.safetensors")
  eval_run "$out" "$c" "$episodes" "$params" "${ev[@]}" || true
  if [ "$ddim" = 1 ] && { [ "$c" = mtdp ] || [ "$c" = mudp ]; }; then
    for spacing in trailing leading; do
      eval_run "$out" "${c}_i_${spacing}" "$episodes" "$params" "${ev[@]}" \
        --sampler ddim --steps 60 --spacing "$spacing" || true
    done
  fi
done
[ "$train_only" = 1 ] || eval_summary "$out" mtdp
