# robosuite ToolHang, Panda, OSC_POSE delta.
# Read by `python -m sim_bridge_py ... --task tool_hang` when no --config is given. The defaults (topics, QoS,
# episode length, cameras, render size, seeds) are in sim_bridge_py/src/sim_bridge_py/config.py; set here
# only what should differ (the keys: that module's docstring; `python -m sim_bridge_py show-config --task
# tool_hang` prints the effective configuration). Unknown keys and values of the wrong type are refused.
task: tool_hang
