#!/usr/bin/env bash
# Training throughput (samples/s) of the lowdim PushT config and the image transformer config:
# a short `mtdp train --max-steps N` of each into a temporary folder (needs the PushT demo zarr,
# see README). PyTorch reference on this machine kind (torch 2.15, 2 threads, fp32, AdamW;
# ../shared/notes/reference-facts.md): lowdim transformer (8 layers, n_emb 256) batch 256:
# 120 samples/s; image transformer + ResNet-18 batch 64: 24 samples/s.
#   benches/bench_train.sh [steps]
set -euo pipefail
cd "$(dirname "$0")/.."
steps=${1:-20}
bin=target/release/mtdp
[ -x "$bin" ] || cargo build --release --locked --bins
for cfg in config/train/pusht_lowdim_mtdp.yaml config/train/pusht_lowdim_dp_transformer.yaml \
           config/train/pusht_image_mtdp.yaml config/train/pusht_image_dp_transformer.yaml; do
  out=$(mktemp -d)
  line=$("$bin" train --config "$cfg" --max-steps "$steps" --out "$out" --quiet)
  echo "$(basename "$cfg" .yaml): $line"
  rm -rf "$out"
done
