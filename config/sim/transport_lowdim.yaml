# robosuite TwoArmTransport from low-dim state: no cameras (no rendering), the published state
# ends with the object state (`object_0` .. `object_40`), as the state-based policies of
# config/train/transport_lowdim_*.yaml are trained on. Defaults and keys: config.py's docstring;
# `python -m sim_bridge_py show-config --task transport --config config/sim/transport_lowdim.yaml`.
task: transport
env: {cameras: [], image_size: 84, object_state: true}
