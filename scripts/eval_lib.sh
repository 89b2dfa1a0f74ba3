# Shared by scripts/eval_table.sh and scripts/ddim_sweep.sh (sourced, not run): one resumable
# 50-seed evaluation through the node, and the table of a folder of such evaluations.
#
# The evaluation protocol: lockstep (the node on sim time, the bridge stepping only once each
# step's chunk is in) with the node's `sim_inference_time_s` fixed (EVAL_SIM_INFERENCE, default
# 0: every chunk is computed from the observation of its first action's step, as
# diffusion_policy evaluates), so a score does not depend on how loaded the machine is.
# EVAL_SIM_INFERENCE=measured gives the real-time schedule instead (older observations the
# longer inference takes).

# eval_run OUT NAME EPISODES PARAMS [demo.sh arguments...]: runs scripts/demo.sh into OUT/NAME
# (log OUT/NAME.log) unless OUT/NAME already holds a results file.
eval_run() {
  local out=$1 name=$2 episodes=$3 params=$4; shift 4
  if ls "$out/$name"/*_node_results.json > /dev/null 2>&1; then
    echo "eval: $name done before ($out/$name)"
    return 0
  fi
  local latency=()
  if [ "${EVAL_SIM_INFERENCE:-0}" != measured ]; then
    latency=(--sim-inference "${EVAL_SIM_INFERENCE:-0}")
  fi
  echo "eval: $name ($params, $episodes episodes)"
  bash scripts/demo.sh --episodes "$episodes" --lockstep "${latency[@]}" --params "$params" \
    --out "$out/$name" "$@" > "$out/$name.log" 2>&1 \
    || { echo "eval: $name failed (log: $out/$name.log)" >&2; return 1; }
}

# eval_summary OUT [REF]: one Markdown row per evaluation under OUT: episodes, successes, the
# score (PushT: mean max coverage reward; robosuite: success rate) with its standard error over
# the evaluation seeds, and with REF (a folder name under OUT) the paired difference to REF
# over the same seeds.
eval_summary() {
  .venv/bin/python - "$@" <<'PY'
import json, math, pathlib, sys

out = pathlib.Path(sys.argv[1])
ref_name = sys.argv[2] if len(sys.argv) > 2 else None


def load(d: pathlib.Path) -> tuple[list[float], int] | None:
    files = sorted(d.glob("*_node_results.json"))
    if not files:
        return None
    doc = json.loads(files[0].read_text())
    eps = doc["episodes"]
    succ = sum(1 for e in eps if e.get("success"))
    if doc.get("task") == "pusht":
        return [e["max_reward"] for e in eps], succ
    return [1.0 if e.get("success") else 0.0 for e in eps], succ


def mean_se(v: list[float]) -> tuple[float, float]:
    m = sum(v) / len(v)
    return m, math.sqrt(sum((x - m) ** 2 for x in v) / max(1, len(v) - 1) / len(v))


ref = load(out / ref_name) if ref_name else None
head = "| evaluation | episodes | success | score (s.e.) |"
print(head + (f" vs {ref_name} (paired) |" if ref_name else ""))
print("|---|---|---|---|" + ("---|" if ref_name else ""))
for d in sorted(p for p in out.iterdir() if p.is_dir()):
    r = load(d)
    if r is None:
        continue
    v, succ = r
    m, se = mean_se(v)
    row = f"| {d.name} | {len(v)} | {succ}/{len(v)} | {m:.3f} ({se:.3f}) |"
    if ref_name:
        diff = ""
        if ref is not None and d.name != ref_name and len(ref[0]) == len(v):
            dm, dse = mean_se([b - a for a, b in zip(ref[0], v)])
            diff = f"{dm:+.3f} ± {dse:.3f}"
        row += f" {diff} |"
    print(row)
PY
}

# train_run CONFIG RUN MTDP: trains CONFIG into the folder RUN with the `mtdp` binary MTDP until
# RUN/latest.safetensors holds the config's whole budget (`max_steps`, else `num_epochs`), then
# marks RUN/done. Resumable: a finished run is not trained again, an interrupted one continues
# with --resume. Log: RUN/train.out.
train_run() {
  local cfg=$1 run=$2 mtdp=$3
  [ -f "$cfg" ] || { echo "train: no training config $cfg" >&2; return 2; }
  if [ -f "$run/done" ]; then
    echo "train: $(basename "$run") done before ($run)"
    return 0
  fi
  local resume=()
  [ -f "$run/latest.state.safetensors" ] && resume=(--resume)
  echo "train: $(basename "$run") ($cfg${resume[*]:+, resuming})"
  mkdir -p "$run"
  "$mtdp" train --config "$cfg" --out "$run" --quiet "${resume[@]}" >> "$run/train.out" 2>&1 \
    || { echo "train: $(basename "$run") failed (log: $run/train.out)" >&2; return 1; }
  # The trainer's last line ("N steps (E epochs) in ...") says "stopped early" when it ended
  # before num_epochs: done when that is the config's max_steps, not when a signal stopped it.
  local last steps budget
  last=$(tail -n 1 "$run/train.out")
  steps=${last%% steps*}
  budget=$(sed -n 's/^max_steps: *//p' "$cfg")
  if [[ $last == *"stopped early"* ]] && [ "$steps" != "$budget" ]; then
    echo "train: $(basename "$run") stopped early at step $steps ($run/train.out)" >&2
    return 1
  fi
  touch "$run/done"
}
