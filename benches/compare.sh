#!/usr/bin/env bash
# Side-by-side benchmark, ours (candle, `mtdp bench`) against PyTorch on this machine, in one run.
#
# Inference (default): every model family at the paper-image preset, batch 1, CPU, forward and
# per-chunk latency for DDPM 100, DDIM 10 / 16 / 60 and DPM-Solver++ 10; one JSON line per run
# from each side, then a table with the torch / ours ratios. The torch side is
# benches/torch_reference.py: diffusion_policy's own modules for dp_transformer and dp_unet, our
# torch ports (benches/torch_models.py, parity-checked against the Rust forward with
# `torch_models.py --parity`) for mtdp, dp_dit and mudp.
# Training (--train): samples/s of one optimizer step (forward, backward, AdamW, EMA; data loading
# excluded on both sides), ours (`mtdp train`, per-step timings of MTDP_PROFILE, as many
# data-parallel workers of one core each as threads; needs the PushT zarrs) against PyTorch f32
# and PyTorch bf16 autocast (CPU, oneDNN; benches/torch_train.py), one row per model / size /
# threads (sizes: benches/README.md):
#   ours         lowdim PushT, 4 layers / n_emb 128, batch 64 (config/train/pusht_lowdim_*.yaml)  mtdp, dp_transformer; 1 and 2 threads
#   reference    lowdim PushT, 8 layers / n_emb 256, batch 256 (the same config, resized)          mtdp, dp_transformer; 1 and 2 threads
#   image_small  config/train/pusht_image_small_*.yaml: 64x64 -> 58x58, ResNet-18 GN width 16, batch 32  mtdp, dp_transformer; 2 threads
#   image        config/train/pusht_image_*.yaml, the paper's: 96x96 -> 84x84, ResNet-18 GN, batch 64  mtdp, dp_transformer; 2 threads
#   unet         config/train/pusht_lowdim_{dp_unet,mudp}.yaml resized: down_dims 128/256/512, batch 256  dp_unet, mudp; 2 threads
# `--engine fast` (the default) appends `engine: fast` and `precision: <--ours-precision, bf16>`
# to each row's config (a family the fast engine does not train yet falls back to `engine:
# reference`, shown in the table); `--engine reference` appends `engine: reference` (candle).
#
#   benches/compare.sh [--runs N] [--unet-runs N] [--warmup N] [--threads N] [--models a,b] [--samplers ddpm:100,...]
#                      [--weights f32,f16]   (our fast path's weight storage; each value is one row of ours)
#   benches/compare.sh --train [--engine fast|reference] [--ours-precision bf16|f32] [--train-steps N]
#                      [--train-warmup N] [--train-sizes ours,reference,image_small,image,unet]
#                      [--train-models mtdp,dp_transformer,dp_unet,mudp] [--train-threads 1,2]
#                      [--torch-precision f32,bf16] [--dataset PATH] [--dataset-64 PATH]
#                      [--amx-peak-gflops G]   (one core's AMX bf16 peak; default 1024 FLOP/cycle x cpu MHz)
#
# torch is NOT a project dependency: it lives in a throwaway venv, $TORCH_PYTHON (default
# /work/torchvenv/bin/python, with torch, diffusers==0.43.0, einops, safetensors, numpy<2), and
# the diffusion_policy source tree is $DP_SRC (default /work/dp_src). Without them only our side
# runs. Load matters on a 2-core machine: the `uptime` load is printed with the results.
set -euo pipefail
cd "$(dirname "$0")/.."

runs=20 unet_runs=3 warmup=3 threads=2 train=0 train_steps=20 train_warmup=3 weights=f32
engine=fast ours_precision=bf16 torch_precision=f32,bf16 train_threads= amx_peak_gflops=
train_sizes=ours,reference,image_small,image,unet train_models=mtdp,dp_transformer,dp_unet,mudp
models=dp_transformer,mtdp:m_self_attention,mtdp:m_cross_attention,mtdp:dit_self_attention,mtdp:dit_cross_attention,dp_dit,dp_unet,mudp
samplers=ddpm:100,ddim:10,ddim:16,ddim:60,dpmpp:10
dataset=${MTDP_DATASET:-data/pusht_expert_200.zarr}
dataset_64=${MTDP_DATASET_64:-data/pusht_expert_200_64.zarr}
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
    --train-warmup) train_warmup=$2; shift 2 ;;
    --train-sizes) train_sizes=$2; shift 2 ;;
    --train-models) train_models=$2; shift 2 ;;
    --train-threads) train_threads=$2; shift 2 ;;
    --engine) engine=$2; shift 2 ;;
    --ours-precision) ours_precision=$2; shift 2 ;;
    --torch-precision) torch_precision=$2; shift 2 ;;
    --amx-peak-gflops) amx_peak_gflops=$2; shift 2 ;;
    --dataset) dataset=$2; shift 2 ;;
    --dataset-64) dataset_64=$2; shift 2 ;;
    -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d'; exit 0 ;;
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
case $engine in fast|reference) ;; *) echo "compare.sh: --engine is fast or reference (got $engine)" >&2; exit 2 ;; esac
# One core's AMX bf16 peak (1024 FLOP per cycle: one 16x16x32 TDPBF16PS per 16 cycles) at the
# clock /proc/cpuinfo reports; a row's peak is threads x this. None without AMX (then '-').
if [ -z "$amx_peak_gflops" ] && grep -qw amx_bf16 /proc/cpuinfo; then
  mhz=$(awk -F: '/^cpu MHz/ {print $2; exit}' /proc/cpuinfo)
  amx_peak_gflops=$(python3 -c "print(round(1024 * float('${mhz:-0}') / 1e3, 1))")
fi
IFS=, read -ra tsizes <<<"$train_sizes"
IFS=, read -ra tmodels <<<"$train_models"
row_threads() {  # size -> the thread counts of its rows
  if [ -n "$train_threads" ]; then echo "${train_threads//,/ }"; return; fi
  case $1 in ours|reference) echo "1 2" ;; *) echo "2" ;; esac
}
row_config() {  # family size -> our side's config of that row (nothing: the pair is not a row)
  case $1:$2 in
    mtdp:ours|dp_transformer:ours) echo "config/train/pusht_lowdim_$1.yaml" ;;
    # the table's UNet configs (down_dims 64/128/256, batch 64) at the benchmark's size, the
    # size benches/torch_train.py builds: down_dims 128/256/512, batch 256
    dp_unet:unet|mudp:unet)
      sed -e 's/down_dims: \[64, 128, 256\]/down_dims: [128, 256, 512]/' -e 's/batch_size: 64/batch_size: 256/' \
          "config/train/pusht_lowdim_$1.yaml" >"$work/unet_$1.yaml"
      grep -q 'down_dims: \[128, 256, 512\]' "$work/unet_$1.yaml" && grep -q 'batch_size: 256' "$work/unet_$1.yaml" \
        || { echo "compare.sh: config/train/pusht_lowdim_$1.yaml no longer resizes to the unet row's size" >&2; exit 1; }
      echo "$work/unet_$1.yaml" ;;
    mtdp:reference|dp_transformer:reference)
      sed -e 's/n_layer: 4/n_layer: 8/' -e 's/n_emb: 128/n_emb: 256/' -e 's/batch_size: 64/batch_size: 256/' \
          -e 's/p_drop_attn: 0.0/p_drop_attn: 0.01/' "config/train/pusht_lowdim_$1.yaml" >"$work/ref_$1.yaml"
      echo "$work/ref_$1.yaml" ;;
    mtdp:image_small|dp_transformer:image_small) echo "config/train/pusht_image_small_$1.yaml" ;;
    mtdp:image|dp_transformer:image) echo "config/train/pusht_image_$1.yaml" ;;
  esac
}
row_dataset() { if [ "$1" = image_small ]; then echo "$dataset_64"; else echo "$dataset"; fi; }
touch "$work/ours_train.jsonl" "$work/torch_train.jsonl"
echo "ours: mtdp train, engine $engine$([ "$engine" = fast ] && echo ", precision $ours_precision"); torch: $torch_precision;" \
     "$train_steps timed steps after $train_warmup"

for size in "${tsizes[@]}"; do
  for fam in "${tmodels[@]}"; do
    cfg=$(row_config "$fam" "$size")
    [ -n "$cfg" ] || continue
    ds=$(row_dataset "$size")
    ths=$(row_threads "$size")
    if ! [ -d "$ds" ]; then
      echo "compare.sh: no dataset at $ds (--dataset / --dataset-64, MTDP_DATASET / MTDP_DATASET_64): ours skipped for $fam $size" >&2
    else
      for th in $ths; do
        tag=${fam}_${size}_$th
        eng=$engine
        while :; do
          # N threads = N data-parallel workers of one core each; `engine:` always (a config without
          # it trains the families the fast engine has with it), `precision:` with the fast engine
          # (the config's own such keys are dropped, so that none is given twice)
          { grep -vE '^(workers|engine|precision):' "$cfg"
            echo "workers: $th"
            echo "engine: $eng"
            if [ "$eng" = fast ]; then echo "precision: $ours_precision"; fi
          } >"$work/cfg_$tag.yaml"
          rc=0
          rm -rf "$work/run_$tag"
          line=$(RAYON_NUM_THREADS=1 MTDP_PROFILE=1 "$bin" train --config "$work/cfg_$tag.yaml" --dataset "$ds" \
                 --max-steps "$((train_steps + train_warmup))" --out "$work/run_$tag" --quiet 2>"$work/run_$tag.err") || rc=$?
          # a family the fast engine does not train yet: that row's ours is the reference engine
          if [ "$rc" != 0 ] && [ "$eng" = fast ] && grep -q "does not train the .* family" "$work/run_$tag.err"; then
            echo "compare.sh: engine fast does not train $fam yet: its rows run engine reference" >&2
            eng=reference
            continue
          fi
          break
        done
        # Per-step time: each `step N: ...` line of MTDP_PROFILE, its `total X ms` if it has one, else
        # the sum of its `X ms` fields (today: forward, backward, optimizer+ema); the first
        # --train-warmup steps are dropped. GFLOP/s hook: a step line's `G GFLOP/s` (the fast
        # engine's achieved rate) goes, as the median over the timed steps, into the row's `gflops`.
        python3 - "$work/run_$tag.err" "$fam" "$size" "$th" "$work/cfg_$tag.yaml" "$line" "$rc" "$eng" \
                  "$ours_precision" "$train_warmup" "$amx_peak_gflops" "$work/run_$tag" <<'PY' | tee -a "$work/ours_train.jsonl"
import json, re, statistics, struct, sys
err_path, fam, size, th, cfg, line, rc, engine, precision, warmup, peak, run = sys.argv[1:]
batch = int(re.search(r"^batch_size:\s*(\d+)", open(cfg).read(), re.M).group(1))
err = open(err_path).read()
steps: list[float] = []
gflops: list[float] = []
for m in list(re.finditer(r"^step \d+:(.*)$", err, re.M))[int(warmup):]:
    body = m.group(1)
    total = re.search(r"total ([\d.]+) ms", body)
    steps.append((float(total.group(1)) if total else sum(float(x) for x in re.findall(r"([\d.]+) ms", body))) / 1e3)
    g = re.search(r"([\d.]+) GFLOP/s", body)
    if g:
        gflops.append(float(g.group(1)))
med = statistics.median(steps) if steps else None
e2e = re.search(r"([\d.]+) samples/s", line)
row = {"model": fam, "size": size, "threads": int(th), "engine": engine,
       "precision": precision if engine == "fast" else "f32", "batch": batch, "step_s_median": med,
       "samples_per_s": batch / med if med else None,
       "end_to_end_samples_per_s": float(e2e.group(1)) if e2e else None, "timed_steps": len(steps)}
# what the run resolved (precision auto -> bf16 / f32, the GEMM ISA): the state file's metadata
try:
    with open(f"{run}/latest.state.safetensors", "rb") as f:
        meta = json.loads(f.read(struct.unpack("<Q", f.read(8))[0])).get("__metadata__", {})
    row.update({k: meta[k] for k in ("engine", "precision", "isa") if k in meta})
except (OSError, ValueError, struct.error):
    pass
if gflops:
    row["gflops"] = statistics.median(gflops)
if peak:
    row["amx_peak_gflops"] = float(peak) * int(th)
if rc != "0" or not steps:
    tail = [l for l in err.splitlines() if l.strip()][-3:]
    row["error"] = f"mtdp train exit {rc}: " + " | ".join(tail)
    print(f"compare.sh: ours {fam} {size} {th} threads: {row['error']}", file=sys.stderr)
print(json.dumps(row))
PY
      done
    fi
    if [ "$have_torch" = 1 ]; then
      "$py" benches/torch_train.py --dp-src "$dp_src" --models "$fam" --sizes "$size" --threads "${ths// /,}" \
        --precision "$torch_precision" --steps "$train_steps" --warmup "$train_warmup" \
        2> >(grep -v Warning >&2) | tee -a "$work/torch_train.jsonl"
    fi
  done
done
echo "load after: $(uptime)"
python3 - "$work/ours_train.jsonl" "$work/torch_train.jsonl" <<'PY'
import json, sys
def rows(p):
    return [json.loads(l) for l in open(p) if l.strip()]
ours_rows, torch_rows = rows(sys.argv[1]), rows(sys.argv[2])
keys: list[tuple] = []
for r in ours_rows + torch_rows:
    k = (r["model"], r["size"], r["threads"])
    if k not in keys:
        keys.append(k)
ours = {(r["model"], r["size"], r["threads"]): r for r in ours_rows}
torch = {(r["model"], r["size"], r["threads"], r["precision"]): r for r in torch_rows}
def num(v, w, p=1):
    return f"{v:{w}.{p}f}" if v is not None else f"{'-':>{w}}"
print(f"\n{'model':15} {'size':11} {'thr':>3} {'batch':>5} {'ours':22} {'ours sps':>9} {'ours e2e':>9} {'torch f32':>9}"
      f" {'torch bf16':>10} {'x f32':>6} {'x bf16':>6} {'GFLOP/s':>8} {'AMX %':>6}")
for k in keys:
    o, f, b = ours.get(k), torch.get(k + ("f32",)), torch.get(k + ("bf16",))
    batch = (o or f or b)["batch"]
    os_ = o["samples_per_s"] if o else None
    fs, bs = (f["samples_per_s"] if f else None), (b["samples_per_s"] if b else None)
    # the AMX hook: `gflops` (achieved) over `peak_gflops` (the engine's own, if it reports one)
    # or `amx_peak_gflops` (threads x compare.sh's per-core figure)
    g, peak = (o.get("gflops"), o.get("peak_gflops") or o.get("amx_peak_gflops")) if o else (None, None)
    amx = f"{100 * g / peak:5.1f}%" if g is not None and peak else f"{'-':>6}"
    eng = f"{o['engine'][:3]} {o['precision']}" + (f" {o['isa']}" if o.get("isa") not in (None, "candle") else "") if o else "-"
    print(f"{k[0]:15} {k[1]:11} {k[2]:3} {batch:5} {eng:22} {num(os_, 9)} {num(o.get('end_to_end_samples_per_s') if o else None, 9)}"
          f" {num(fs, 9)} {num(bs, 10)} {num(os_ / fs if os_ and fs else None, 6, 2)}"
          f" {num(os_ / bs if os_ and bs else None, 6, 2)} {num(g, 8, 0)} {amx}")
print("ours = the engine (fas[t] / ref[erence]), precision and GEMM ISA our run resolved (its state metadata)\n"
      "sps = batch / median step time (forward + backward + AdamW + EMA; ours also gathers and normalizes the batch in it, torch uses ready tensors); ours e2e = mtdp\n"
      "train's own mean incl. data loading; x f32 / x bf16 = ours / torch f32 and ours / torch bf16 autocast (> 1: ours\n"
      "is faster); GFLOP/s = ours' achieved rate (the `gflops` of its row, from MTDP_PROFILE; '-' where it prints none);\n"
      "AMX % = that rate / the row's peak (`peak_gflops`, else threads x one core's AMX bf16 peak)")
PY
