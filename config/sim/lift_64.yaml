# robosuite Lift at 64x64 (what config/train/robosuite_lift_image_mtdp.yaml trains on: a size 2 CPU
# cores can train), otherwise the defaults of lift (sim_bridge_py/src/sim_bridge_py/config.py)
task: lift
env:
  image_size: 64
