# robosuite Lift, Panda, OSC_POSE delta.
# Read by `python -m sim_bridge_py ... --task lift` when no --config is given. The defaults (topics, QoS,
# episode length, cameras, render size, seeds) are in sim_bridge_py/src/sim_bridge_py/config.py; set here
# only what should differ (the keys: that module's docstring; `python -m sim_bridge_py show-config --task
# lift` prints the effective configuration). Unknown keys and values of the wrong type are refused.
task: lift
