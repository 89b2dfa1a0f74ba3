#!/usr/bin/env bash
# Side-by-side benchmark, ours (candle, `mtdp bench`) against PyTorch on this machine, in one run.
#
# Inference (default): every model family at the paper-image preset, batch 1, CPU, forward and
# per-chunk latency for DDPM 100, DDIM 10 / 16 / 60 and DPM-Solver++ 10; one JSON line per run
# from each side, then a table with the torch / ours ratios. The torch side is
# benches/torch_reference.py: diffusion_policy's own modules for dp_transformer and dp_unet, our
# torch ports (benches/torch_models.py, parity-checked against the Rust forward with
# `torch_models.py --parity`) for mtdp, dp_dit and mudp.
# Training (--train): samples/s of one optimizer step, lowdim PushT transformer (dp_transformer
# and mtdp) at our config size (4 layers, n_emb 128, batch 64) and at the reference size
# (8 layers, n_emb 256, batch 256), 1 and 2 threads, and the paper's image config
# (config/train/pusht_image_*.yaml: ResNet-18 GN + SpatialSoftmax trained with the transformer,
# two 96x96 frames cropped to 84, batch 64), 2 threads; ours from `mtdp train` with as many
# data-parallel workers as threads (per-step timings of
# MTDP_PROFILE, data loading excluded as on the torch side; needs the PushT zarr), torch from
# benches/torch_train.py.
#
#   benches/compare.sh [--runs N] [--unet-runs N] [--warmup N] [--threads N] [--models a,b] [--samplers ddpm:100,...]
#                      [--weights f32,f16]   (our fast path's weight storage; each value is one row of ours)
#   benches/compare.sh --train [--train-steps N] [--dataset PATH]
#
# torch is NOT a project dependency: it lives in a throwaway venv, $TORCH_PYTHON (default
# /work/torchvenv/bin/python, with torch, diffusers==0.43.0, einops, safetensors, numpy<2), and
# the diffusion_policy source tree is $DP_SRC (default /work/dp_src). Without them only our side
# runs. Load matters on a 2-core machine: the `uptime` load is printed with the results.
set -euo pipefail
cd "$(dirname "$0")/.."

runs=20 unet_runs=3 warmup=3 threads=2 train=0 train_steps=20 weights=f32
models=dp_transformer,mtdp:m_self_attention,mtdp:m_cross_attention,mtdp:dit_self_attention,mtdp:dit_cross_attention,dp_dit,dp_unet,mudp
samplers=ddpm:100,ddim:10,ddim:16,ddim:60,dpmpp:10
dataset=${MTDP_DATASET:-data/pusht_expert_200.zarr}
while [ $# -gt 0 ]; do
  case $1 in
    --runs) runs=$2; shift 2 ;;
    --unet-runs) unet_runs=$2; shift 2 ;;
    --warmup) warmup=$2; shift 2 ;;
    --threads) threads=$2; shift 2 ;;
    --models) models=$2; shift 2 ;;
    --samplers) samplers=$2; shift 2 ;;
    --weights) weights=$2; shift 2 ;;
    --train) train=1; shift ;;
    --train-steps) train_steps=$2; shift 2 ;;
    --dataset) dataset=$2; shift 2 ;;
    -h|--help) sed -n '2,25p' "$0"; exit 0 ;;
    *) echo "compare.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done

bin=target/release/mtdp
[ -x "$bin" ] || cargo build --release --locked --bins
py=${TORCH_PYTHON:-/work/torchvenv/bin/python}
dp_src=${DP_SRC:-/work/dp_src}
have_torch=1
if ! [ -x "$py" ] || ! "$py" -c 'import torch, diffusers, einops' 2>/dev/null; then
  echo "compare.sh: no PyTorch interpreter at $py (set TORCH_PYTHON to a python with torch, diffusers, einops," \
       "safetensors): running ours only" >&2
  have_torch=0
elif ! [ -d "$dp_src/diffusion_policy/model" ]; then
  echo "compare.sh: no diffusion_policy source at $dp_src (set DP_SRC): running ours only" >&2
  have_torch=0
fi

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
echo "load before: $(uptime)"

if [ "$train" = 0 ]; then
  IFS=, read -ra ms <<<"$models"
  IFS=, read -ra ss <<<"$samplers"
  IFS=, read -ra ws <<<"$weights"
  for m in "${ms[@]}"; do
    r=$runs
    case $m in dp_unet|mudp) r=$unet_runs ;; esac
    for s in "${ss[@]}"; do
      for w in "${ws[@]}"; do
        RAYON_NUM_THREADS=$threads "$bin" bench --model "$m" --preset paper-image --sampler "${s%%:*}" \
          --steps "${s##*:}" --runs "$r" --warmup "$warmup" --weights "$w" --json | tee -a "$work/ours.jsonl"
      done
    done
  done
  if [ "$have_torch" = 1 ]; then
    "$py" benches/torch_reference.py --dp-src "$dp_src" --models "$models" --samplers "$samplers" \
      --runs "$runs" --unet-runs "$unet_runs" --warmup "$warmup" --threads "$threads" 2> >(grep -v Warning >&2) | tee "$work/torch.jsonl"
  fi
  touch "$work/torch.jsonl"
  echo "load after: $(uptime)"
  python3 - "$work/ours.jsonl" "$work/torch.jsonl" <<'PY'
import json, sys
ours = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
torch = {(r["model"], r["sampler"], r["steps"]): r for r in (json.loads(l) for l in open(sys.argv[2]) if l.strip())}
def f(v, w, p):
    return f"{v:{w}.{p}f}" if v is not None else f"{'-':>{w}}"
print(f"\n{'model':26} {'sampler':9} {'ours fwd':>9} {'torch fwd':>9} {'x':>5} {'ours chunk':>10} {'torch chunk':>11} {'x':>5}"
      f" {'RSS ours':>8} {'RSS torch':>9}  torch side")
for r in ours:
    t = torch.get((r["model"], r["sampler"], r["steps"]))
    tf, tc = (t["forward_ms_median"], t["chunk_ms_median"]) if t else (None, None)
    label = r["model"] + (" [f16]" if r.get("weights") == "f16" else "")
    print(f"{label:26} {r['sampler'] + ' ' + str(r['steps']):9} {f(r['forward_ms_median'], 9, 2)} {f(tf, 9, 2)}"
          f" {f(tf / r['forward_ms_median'] if t else None, 5, 2)} {f(r['chunk_ms_median'], 10, 1)} {f(tc, 11, 1)}"
          f" {f(tc / r['chunk_ms_median'] if t else None, 5, 2)} {f(r['peak_rss_mb'], 8, 0)} {f(t['peak_rss_mb'] if t else None, 9, 0)}"
          f"  {t['impl'] if t else '-'}")
print("times in ms (medians); x = torch / ours (> 1: ours is faster); RSS = peak resident MiB of each process")
PY
  exit 0
fi

# --- training throughput ---
if ! [ -d "$dataset" ]; then
  echo "compare.sh: no dataset at $dataset (--dataset or MTDP_DATASET): our training side is skipped" >&2
else
  for fam in mtdp dp_transformer; do
    for size in ours reference image; do
      cfg=config/train/pusht_lowdim_$fam.yaml
      thread_counts="1 2"
      if [ "$size" = reference ]; then
        sed -e 's/n_layer: 4/n_layer: 8/' -e 's/n_emb: 128/n_emb: 256/' -e 's/batch_size: 64/batch_size: 256/' \
            -e 's/p_drop_attn: 0.0/p_drop_attn: 0.01/' "$cfg" >"$work/ref_$fam.yaml"
        cfg=$work/ref_$fam.yaml
      elif [ "$size" = image ]; then
        # the paper's image config (ResNet-18 GN + SpatialSoftmax, 8 layers, n_emb 256, batch 64)
        cfg=config/train/pusht_image_$fam.yaml
        thread_counts="2"
      fi
      for th in $thread_counts; do
        out=$work/run_${fam}_${size}_$th
        # N threads = N data-parallel workers of one core each (`workers:` in the config)
        { cat "$cfg"; echo "workers: $th"; } >"$work/cfg_${fam}_${size}_$th.yaml"
        line=$(RAYON_NUM_THREADS=1 MTDP_PROFILE=1 "$bin" train --config "$work/cfg_${fam}_${size}_$th.yaml" \
               --dataset "$dataset" --max-steps "$((train_steps + 3))" --out "$out" --quiet 2>"$out.err")
        python3 - "$out.err" "$fam" "$size" "$th" "$cfg" "$line" <<'PY' | tee -a "$work/ours_train.jsonl"
import json, re, sys
err, fam, size, th, cfg, line = sys.argv[1:]
batch = int(re.search(r"batch_size:\s*(\d+)", open(cfg).read()).group(1))
steps = [sum(float(x) for x in m.groups()) / 1e3 for m in
         re.finditer(r"forward (\S+) ms, backward (\S+) ms, optimizer\+ema (\S+) ms", open(err).read())][3:]
med = sorted(steps)[len(steps) // 2] if steps else float("nan")
e2e = re.search(r"([\d.]+) samples/s", line)
print(json.dumps({"model": fam, "size": size, "threads": int(th), "batch": batch, "step_s_median": med,
                  "samples_per_s": batch / med, "end_to_end_samples_per_s": float(e2e.group(1)) if e2e else None}))
PY
      done
    done
  done
fi
if [ "$have_torch" = 1 ]; then
  { "$py" benches/torch_train.py --dp-src "$dp_src" --steps "$train_steps" --sizes ours,reference
    "$py" benches/torch_train.py --dp-src "$dp_src" --steps "$train_steps" --sizes image --threads 2
  } 2> >(grep -v Warning >&2) | tee "$work/torch_train.jsonl"
fi
touch "$work/ours_train.jsonl" "$work/torch_train.jsonl"
echo "load after: $(uptime)"
python3 - "$work/ours_train.jsonl" "$work/torch_train.jsonl" <<'PY'
import json, sys
rows = lambda p: {(r["model"], r["size"], r["threads"]): r for r in (json.loads(l) for l in open(p) if l.strip())}
ours, torch = rows(sys.argv[1]), rows(sys.argv[2])
print(f"\n{'model':15} {'size':10} {'thr':>3} {'batch':>5} {'ours sps':>9} {'ours e2e':>9} {'torch sps':>9} {'x':>5}")
for k in sorted(set(ours) | set(torch)):
    o, t = ours.get(k), torch.get(k)
    b = (o or t)["batch"]
    os_, ts = (o["samples_per_s"] if o else None), (t["samples_per_s"] if t else None)
    e2e = o.get("end_to_end_samples_per_s") if o else None
    fmt = lambda v: f"{v:9.1f}" if v is not None else f"{'-':>9}"
    x = f"{os_ / ts:5.2f}" if os_ and ts else f"{'-':>5}"
    print(f"{k[0]:15} {k[1]:10} {k[2]:3} {b:5} {fmt(os_)} {fmt(e2e)} {fmt(ts)} {x}")
print("sps = batch / median step time (forward + backward + AdamW + EMA, data loading excluded);"
      " ours e2e = mtdp train's own mean incl. data loading; x = ours / torch (> 1: ours is faster)")
PY
