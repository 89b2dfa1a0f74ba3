# gym-pusht PushT-v0: camera `top`; state kp0_x..kp8_y, agent_x, agent_y; actions action_x, action_y in [0, 512].
# Read by `python -m sim_bridge_py ... --task pusht` when no --config is given. The defaults (topics, QoS,
# episode length, cameras, render size, seeds) are in sim_bridge_py/src/sim_bridge_py/config.py; set here
# only what should differ (the keys: that module's docstring; `python -m sim_bridge_py show-config --task
# pusht` prints the effective configuration). Unknown keys and values of the wrong type are refused.
task: pusht
