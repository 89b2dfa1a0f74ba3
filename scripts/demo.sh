#!/usr/bin/env bash
# The main job: simulated episodes driven by the Rust policy node over ROS 2 topics.
#   scripts/demo.sh [--task pusht|lift|...] [--model mtdp|mtdp_i|dp_transformer|...] [--obs lowdim|image]
#                   [--episodes N] [--params FILE] [--sim-config FILE] [--out DIR] [--seed S]
#                   [--checkpoint F] [--sampler ddpm|ddim|dpmpp --steps N] [--spacing leading|trailing|linspace]
#                   [--lockstep [--sim-inference S]] [--max-steps N]
#                   [--node BIN]
# --checkpoint / --sampler / --steps / --spacing override the parameter file (`-p name:=value`).
# Starts target/release/mtdp_node with config/pusht_<obs>_<model>.yaml (PushT; the image policies
# see 64x64 frames, so --obs image defaults the bridge to config/sim/pusht_64.yaml) or
# config/robosuite_<task>_<model>.yaml (robosuite tasks) on loopback DDS with a fresh
# ROS_DOMAIN_ID, runs the simulator bridge (config/sim/<task>.yaml unless --sim-config) for N
# episodes, prints the results table and writes a rollout video of the first episode under --out.
# --lockstep: the node on simulated time (use_sim_time:=true) and the bridge publishing /clock and
# stepping only once each step's chunk is in: the schedule of real time, as fast as inference allows.
# --sim-inference S: with --lockstep, the node schedules chained chunks with an inference time of
# S seconds of sim time instead of the measured one (0: each chunk from its first action's step;
# scores then do not depend on the machine's load).
set -euo pipefail
cd "$(dirname "$0")/.."
task=pusht model=mtdp obs=lowdim episodes=3 out=out/demo params="" seed=100000
checkpoint="" sampler="" steps="" spacing="" sim_config="" lockstep=0 sim_inference="" max_steps="" node=target/release/mtdp_node
while [ $# -gt 0 ]; do
  case "$1" in
    --task) task=$2; shift 2 ;;
    --model) model=$2; shift 2 ;;
    --obs) obs=$2; shift 2 ;;
    --episodes) episodes=$2; shift 2 ;;
    --params) params=$2; shift 2 ;;
    --sim-config) sim_config=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    --seed) seed=$2; shift 2 ;;
    --checkpoint) checkpoint=$2; shift 2 ;;
    --sampler) sampler=$2; shift 2 ;;
    --steps) steps=$2; shift 2 ;;
    --spacing) spacing=$2; shift 2 ;;
    --lockstep) lockstep=1; shift ;;
    --sim-inference) sim_inference=$2; shift 2 ;;
    --max-steps) max_steps=$2; shift 2 ;;
    --node) node=$2; shift 2 ;;
    *) echo "demo.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
if [ -z "$params" ]; then
  if [ "$task" = pusht ]; then params=config/pusht_${obs}_${model}.yaml
  else params=config/robosuite_${task}_${model}.yaml; fi
fi
case "$obs" in
  lowdim) ;;
  image) if [ "$task" = pusht ] && [ -z "$sim_config" ]; then sim_config=config/sim/pusht_64.yaml; fi ;;
  *) echo "demo.sh: --obs is lowdim or image, not $obs" >&2; exit 2 ;;
esac
sim_args=()
if [ -n "$sim_config" ]; then
  [ -f "$sim_config" ] || { echo "demo.sh: no simulator config $sim_config (see config/sim/)" >&2; exit 2; }
  sim_args+=(--config "$sim_config")
fi
[ -f "$params" ] || { echo "demo.sh: no parameter file $params (see config/)" >&2; exit 2; }
py=.venv/bin/python
[ -x "$node" ] || { echo "demo.sh: $node is missing: run make setup" >&2; exit 2; }
[ -x "$py" ] || { echo "demo.sh: $py is missing: run make setup" >&2; exit 2; }
mkdir -p "$out"
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-$(( 100 + $$ % 100 ))}
export ROS_LOCALHOST_ONLY=1
export MUJOCO_GL=${MUJOCO_GL:-egl}
echo "demo: task $task, params $params, $episodes episode(s), ROS_DOMAIN_ID $ROS_DOMAIN_ID"
overrides=()
[ -z "$checkpoint" ] || overrides+=(-p "checkpoint:=$checkpoint")
[ -z "$sampler" ] || overrides+=(-p "sampler:=$sampler")
[ -z "$steps" ] || overrides+=(-p "num_inference_steps:=$steps")
[ -z "$spacing" ] || overrides+=(-p "timestep_spacing:=$spacing")
[ -z "$max_steps" ] || sim_args+=(--max-steps "$max_steps")
if [ "$lockstep" = 1 ]; then
  overrides+=(-p "use_sim_time:=true")
  sim_args+=(--lockstep)
  [ -z "$sim_inference" ] || overrides+=(-p "sim_inference_time_s:=$sim_inference")
elif [ -n "$sim_inference" ]; then
  echo "demo.sh: --sim-inference needs --lockstep" >&2; exit 2
fi
"$node" --ros-args --params-file "$params" "${overrides[@]}" > "$out/node.log" 2>&1 &
node_pid=$!
trap 'kill $node_pid 2>/dev/null || true; wait $node_pid 2>/dev/null || true' EXIT
"$py" -m sim_bridge_py run --task "$task" --episodes "$episodes" --seed "$seed" --out "$out" \
  --video 0 --wait-for-node 60 "${sim_args[@]}"
echo "demo: results and video in $out (node log: $out/node.log)"
