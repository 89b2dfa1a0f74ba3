#!/usr/bin/env bash
# Re-evaluates every shipped checkpoint through the node: each parameter file of config/ whose
# checkpoint is in checkpoints/ runs `scripts/demo.sh --lockstep` over the test seeds
# (100000 + i), then one table of all results (docs/results.md explains the columns).
#   scripts/eval_table.sh [--episodes 50] [--out runs/eval_table] [--only "pusht_lowdim_mtdp mudp"]
#                         [--spacing leading|trailing]
# --only: run the parameter files whose name contains one of these words.
# --spacing: also run each DDIM file (the "-I" rows) with this timestep spacing, as
#   <name>_<spacing> (the paper's -I rows use diffusers' `leading`; `trailing` is the
#   schedule-consistent one).
# Resumable: a parameter file whose results file exists under --out is not run again.
set -euo pipefail
cd "$(dirname "$0")/.."
episodes=50 out=runs/eval_table only="" spacing=""
while [ $# -gt 0 ]; do
  case $1 in
    --episodes) episodes=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    --only) only=$2; shift 2 ;;
    --spacing) spacing=$2; shift 2 ;;
    *) echo "eval_table.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
mkdir -p "$out"
# The checkpoint a parameter file names (the `checkpoint:` line under ros__parameters).
checkpoint_of() { sed -n 's/^ *checkpoint: *//p' "$1" | head -n 1; }
sampler_of() { sed -n 's/^ *sampler: *//p' "$1" | head -n 1; }
run() { # name, params file, demo.sh arguments...
  local name=$1 params=$2; shift 2
  if ls "$out/$name"/*_node_results.json > /dev/null 2>&1; then
    echo "eval_table: $name done before ($out/$name)"
    return
  fi
  echo "eval_table: $name ($params, $episodes episodes)"
  bash scripts/demo.sh --episodes "$episodes" --lockstep --params "$params" --out "$out/$name" "$@" \
    > "$out/$name.log" 2>&1 || echo "eval_table: $name failed (log: $out/$name.log)" >&2
}
# The bridge arguments of each parameter file (its task, and the simulator config that renders
# what its checkpoint was trained on); a file not listed here runs as PushT low-dim.
bridge_args() {
  case $1 in
    pusht_image_*) echo "--obs image" ;;
    robosuite_lift_*) echo "--task lift --sim-config config/sim/lift_64.yaml" ;;
    robosuite_*) echo "--task $(echo "${1#robosuite_}" | sed -E 's/_(image_|lowdim_)?(mtdp|mudp|dp_unet|dp_transformer|dp_dit)(_[a-z0-9]+)?$//')" ;;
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
  run "$name" "$params" "${args[@]}"
  if [ -n "$spacing" ] && [ "$(sampler_of "$params")" = ddim ]; then
    run "${name}_${spacing}" "$params" "${args[@]}" --spacing "$spacing"
  fi
done
.venv/bin/python - "$out" <<'PY'
import json, math, pathlib, sys
out = pathlib.Path(sys.argv[1])
print("| parameter file | episodes | success | score (s.e.) |")
print("|---|---|---|---|")
for d in sorted(p for p in out.iterdir() if p.is_dir()):
    files = sorted(d.glob("*_node_results.json"))
    if not files:
        continue
    eps = json.loads(files[0].read_text())["episodes"]
    succ = sum(1 for e in eps if e.get("success"))
    # PushT: the paper's score (mean max coverage reward); the others: the success rate
    if json.loads(files[0].read_text()).get("task") == "pusht":
        v = [e["max_reward"] for e in eps]
    else:
        v = [1.0 if e.get("success") else 0.0 for e in eps]
    m = sum(v) / len(v)
    se = math.sqrt(sum((x - m) ** 2 for x in v) / max(1, len(v) - 1) / len(v))
    print(f"| {d.name} | {len(eps)} | {succ}/{len(eps)} | {m:.3f} ({se:.3f}) |")
PY
