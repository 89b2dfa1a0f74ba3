# robosuite TwoArmTransport (2 x Panda, OSC_POSE delta actions, 14-D) from low-dim state: the network, optimizer and schedule of
# config/train/can_lowdim_mudp.yaml (equal across this task's cells), on eef position (3),
# eef quaternion (4) and gripper fingers (2) per arm and robosuite's `object-state` (41 values):
# 59 values per step; 60 epochs, the budget of every transport cell (a long-horizon task,
# budgeted like Square). The scripted expert succeeds in 100 % of the test seeds.
# Data: python -m sim_bridge_py collect --task transport --episodes 200 --no-images
#         --out data/transport_expert_200_lowdim.hdf5
name: transport_lowdim_mudp
seed: 42
dataset:
  path: data/transport_expert_200_lowdim.hdf5
  layout: keys
  val_ratio: 0.02
  seed: 42
policy:
  task: robosuite_transport_lowdim
  horizon: 16
  n_obs_steps: 2
  n_action_steps: 8
  action_dim: 14
  obs:
    low_dim:
      - {name: robot0_eef_pos, dim: 3}
      - {name: robot0_eef_quat, dim: 4}
      - {name: robot0_gripper_qpos, dim: 2}
      - {name: robot1_eef_pos, dim: 3}
      - {name: robot1_eef_quat, dim: 4}
      - {name: robot1_gripper_qpos, dim: 2}
      - {name: object, dim: 41}
  model:
    family: mudp
    input_dim: 14
    global_cond_dim: 118
    n_obs_steps: 2
    diffusion_step_embed_dim: 128
    down_dims: [64, 128, 256]
    kernel_size: 5
    n_groups: 8
    cond_predict_scale: true
    n_head: 4
    mlp_ratio: 4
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
  lr: 1.0e-4
  betas: [0.95, 0.999]
  weight_decay: 1.0e-6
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
