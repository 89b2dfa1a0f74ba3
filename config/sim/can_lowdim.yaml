# robosuite PickPlaceCan from low-dim state: no cameras (no rendering), the published state
# ends with the object state (`object_0` .. `object_13`), as the state-based policies of
# config/train/can_lowdim_*.yaml were trained on. Defaults and keys: config.py's docstring;
# `python -m sim_bridge_py show-config --task can --config config/sim/can_lowdim.yaml`.
task: can
env: {cameras: [], image_size: 84, object_state: true}
