#!/usr/bin/env bash
# Soak: the node serving the shipped PushT image policy at 10 Hz for a long run (default one
# hour of back-to-back episodes through the bridge, real time), its resident memory and open
# file descriptors sampled every minute. Prints the first and the last sample and the largest
# RSS; the samples go to <out>/soak.csv.
#   benches/soak.sh [--minutes 60] [--params config/pusht_image_mtdp_i.yaml] [--out runs/soak]
set -euo pipefail
cd "$(dirname "$0")/.."
minutes=60 params=config/pusht_image_mtdp_i.yaml out=runs/soak node=target/release/mtdp_node
while [ $# -gt 0 ]; do
  case "$1" in
    --minutes) minutes=$2; shift 2 ;;
    --params) params=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    --node) node=$2; shift 2 ;;
    *) echo "soak.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
[ -x "$node" ] || { echo "soak.sh: $node is missing: run make setup" >&2; exit 2; }
mkdir -p "$out"
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-$(( 100 + $$ % 100 ))} ROS_LOCALHOST_ONLY=1 MUJOCO_GL=${MUJOCO_GL:-egl}
"$node" --ros-args --params-file "$params" > "$out/node.log" 2>&1 &
node_pid=$!
# 300-step episodes at 10 Hz: 30 s each
episodes=$(( minutes * 2 ))
.venv/bin/python -m sim_bridge_py run --task pusht --config config/sim/pusht_64.yaml --episodes "$episodes" \
  --out "$out" --wait-for-node 60 > "$out/bridge.log" 2>&1 &
bridge_pid=$!
trap 'kill $bridge_pid $node_pid 2>/dev/null || true; wait 2>/dev/null || true' EXIT
echo "minute,rss_kib,fds,threads" > "$out/soak.csv"
sample() {
  local rss fds thr
  rss=$(awk '/^VmRSS/ {print $2}' "/proc/$node_pid/status")
  thr=$(awk '/^Threads/ {print $2}' "/proc/$node_pid/status")
  fds=$(ls "/proc/$node_pid/fd" | wc -l)
  echo "$1,$rss,$fds,$thr" >> "$out/soak.csv"
}
sleep 60  # discovery and the first episode
for m in $(seq 0 "$minutes"); do
  kill -0 "$node_pid" 2>/dev/null || { echo "soak.sh: the node died (see $out/node.log)" >&2; exit 1; }
  sample "$m"
  [ "$m" = "$minutes" ] || sleep 60
done
first=$(sed -n 2p "$out/soak.csv"); last=$(tail -1 "$out/soak.csv")
max_rss=$(tail -n +2 "$out/soak.csv" | cut -d, -f2 | sort -n | tail -1)
echo "soak: ${minutes} min at 10 Hz ($params): start minute,rss_kib,fds,threads = $first; end = $last; max rss ${max_rss} KiB"
grep -E "success_rate" "$out/bridge.log" || echo "soak: bridge still running its episodes (see $out/bridge.log)"
