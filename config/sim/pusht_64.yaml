# gym-pusht PushT-v0 rendered at 64x64 (what config/train/pusht_image_small_*.yaml train on: a size two
# CPU cores can train), otherwise the defaults of pusht (sim_bridge_py/src/sim_bridge_py/config.py)
task: pusht
env:
  render_size: 64
