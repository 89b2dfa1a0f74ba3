#!/usr/bin/env bash
# Inference benchmark of every model family at the paper's image config (batch 1, CPU):
# forward and per-chunk latency for DDPM 100 and DDIM 10 / 16 / 60, one JSON line each, then a
# table. The PyTorch reference numbers measured on this machine kind (torch 2.15, 2 threads;
# see ../shared/notes/reference-facts.md) are printed beside ours; a torch-side script that
# re-measures them in the same run is not written yet.
#   benches/bench_inference.sh [runs]
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-20}
bin=target/release/mtdp
[ -x "$bin" ] || cargo build --release --locked --bins
out=$(mktemp)
for model in dp_transformer mtdp:m_self_attention mtdp:m_cross_attention mtdp:dit_self_attention \
             mtdp:dit_cross_attention dp_dit dp_unet mudp; do
  for s in "ddpm 100" "ddim 10" "ddim 16" "ddim 60"; do
    set -- $s
    r=$runs
    case $model in dp_unet|mudp) r=3 ;; esac
    "$bin" bench --model "$model" --preset paper-image --sampler "$1" --steps "$2" --runs "$r" --json | tee -a "$out"
  done
done
python3 - "$out" <<'PY'
import json, sys
ref = {("dp_transformer", "ddpm", 100): (4.8, 508.0), ("dp_unet", "ddpm", 100): (79.0, 8500.0)}
print(f"{'model':28} {'sampler':10} {'fwd ms':>8} {'chunk ms':>10} {'torch fwd':>10} {'torch chunk':>12} {'GFLOP/s':>8} {'peak%':>6} {'RSS MiB':>8}")
for line in open(sys.argv[1]):
    r = json.loads(line)
    t = ref.get((r["model"], r["sampler"], r["steps"]))
    tf, tc = (f"{t[0]:.1f}", f"{t[1]:.0f}") if t else ("-", "-")
    print(f"{r['model']:28} {r['sampler']+' '+str(r['steps']):10} {r['forward_ms_median']:8.2f} {r['chunk_ms_median']:10.1f} {tf:>10} {tc:>12} {r['gflops']:8.1f} {100*r['peak_fraction']:6.1f} {r['peak_rss_mb']:8.0f}")
PY
rm -f "$out"
