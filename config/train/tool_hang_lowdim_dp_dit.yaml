# robosuite ToolHang (Panda, OSC_POSE delta actions, 7-D) from low-dim state: the network, optimizer and schedule of
# config/train/can_lowdim_dp_dit.yaml (equal across this task's cells), on eef position (3),
# eef quaternion (4) and gripper fingers (2) per arm and robosuite's `object-state` (44 values):
# 53 values per step; 60 epochs, the budget of every tool_hang cell (a long-horizon task,
# budgeted like Square). The scripted expert succeeds in 92 % (46/50) of the test seeds.
# Data: python -m sim_bridge_py collect --task tool_hang --episodes 200 --no-images
#         --out data/tool_hang_expert_200_lowdim.hdf5
name: tool_hang_lowdim_dp_dit
seed: 42
dataset:
  path: data/tool_hang_expert_200_lowdim.hdf5
  layout: keys
  val_ratio: 0.02
  seed: 42
policy:
  task: robosuite_tool_hang_lowdim
  horizon: 10
  n_obs_steps: 2
  n_action_steps: 8
  action_dim: 7
  obs:
    low_dim:
      - {name: robot0_eef_pos, dim: 3}
      - {name: robot0_eef_quat, dim: 4}
      - {name: robot0_gripper_qpos, dim: 2}
      - {name: object, dim: 44}
  model:
    family: dp_dit
    input_dim: 7
    output_dim: 7
    horizon: 10
    n_obs_steps: 2
    cond_dim: 53
    n_layer: 4
    n_head: 4
    n_emb: 128
    p_drop_emb: 0.0
    p_drop_attn: 0.0
  schedule:
    num_train_timesteps: 100
    beta_schedule: squaredcos_cap_v2
    clip_sample: true
    prediction_type: epsilon
  sampler:
    kind: ddpm
    num_inference_steps: 100
    timestep_spacing: trailing
normalizer: limits
optimizer:
  lr: 3.0e-4
  betas: [0.9, 0.95]
  weight_decay: 1.0e-3
lr_schedule: cosine
lr_warmup_steps: 500
ema:
  power: 0.75
  max_value: 0.9999
batch_size: 64
num_epochs: 60
checkpoint_every_epochs: 5
val_every_epochs: 1
log_every_steps: 10
