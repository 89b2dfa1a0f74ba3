# robosuite ToolHang from low-dim state: no cameras (no rendering), the published state
# ends with the object state (`object_0` .. `object_43`), as the state-based policies of
# config/train/tool_hang_lowdim_*.yaml are trained on. Defaults and keys: config.py's docstring;
# `python -m sim_bridge_py show-config --task tool_hang --config config/sim/tool_hang_lowdim.yaml`.
task: tool_hang
env: {cameras: [], image_size: 84, object_state: true}
