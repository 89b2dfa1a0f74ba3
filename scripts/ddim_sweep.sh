#!/usr/bin/env bash
# The DDIM sweep of one shipped policy through the node (lockstep, 50 test seeds by default):
# DDPM 100 as the reference, then DDIM at each step count with each timestep spacing, then one
# table of the scores (PushT: mean max coverage reward) with standard errors, and each DDIM row's
# paired difference to DDPM 100 over the same seeds.
#   scripts/ddim_sweep.sh [--params config/pusht_lowdim_mtdp.yaml] [--episodes 50]
#                         [--steps "10 20 40 60 80 100"] [--spacings "trailing leading"]
#                         [--out runs/ddim_sweep]
# Resumable: a run whose results file exists is not repeated.
set -euo pipefail
cd "$(dirname "$0")/.."
params=config/pusht_lowdim_mtdp.yaml episodes=50 steps="10 20 40 60 80 100"
spacings="trailing leading" out=runs/ddim_sweep
while [ $# -gt 0 ]; do
  case $1 in
    --params) params=$2; shift 2 ;;
    --episodes) episodes=$2; shift 2 ;;
    --steps) steps=$2; shift 2 ;;
    --spacings) spacings=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    *) echo "ddim_sweep.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
run() { # name, demo.sh overrides...
  local name=$1; shift
  if [ ! -f "$out/$name/pusht_node_results.json" ]; then
    bash scripts/demo.sh --episodes "$episodes" --lockstep --params "$params" --out "$out/$name" "$@" \
      > "$out/$name.log" 2>&1
  fi
}
mkdir -p "$out"
run ddpm100 --sampler ddpm --steps 100
for n in $steps; do
  for sp in $spacings; do
    run "ddim${n}_${sp}" --sampler ddim --steps "$n" --spacing "$sp"
  done
done
python3 - "$out" <<'PY'
import json, math, pathlib, sys
out = pathlib.Path(sys.argv[1])
def load(name):
    p = out / name / "pusht_node_results.json"
    return [e["max_reward"] for e in json.loads(p.read_text())["episodes"]] if p.exists() else None
def mean_se(v):
    m = sum(v) / len(v)
    return m, math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1) / len(v))
ref = load("ddpm100")
print("| sampler | score | s.e. | vs DDPM 100 (paired) |")
print("|---|---|---|---|")
for d in sorted(p for p in out.iterdir() if (p / "pusht_node_results.json").exists()):
    r = load(d.name)
    m, se = mean_se(r)
    diff = ""
    if ref is not None and d.name != "ddpm100" and len(ref) == len(r):
        dm, dse = mean_se([b - a for a, b in zip(ref, r)])
        diff = f"{dm:+.3f} ± {dse:.3f}"
    print(f"| {d.name} | {m:.3f} | {se:.3f} | {diff} |")
PY
