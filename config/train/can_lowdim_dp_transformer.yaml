# robosuite PickPlaceCan (Panda, OSC_POSE delta actions, 7-D) from low-dim state with the
# dp_transformer network, sized for CPU training like the PushT rows: eef position (3), eef quaternion (4),
# gripper fingers (2) and the object state (14, robosuite's `object-state`: can pose and its
# offset to the gripper): cond 23 per step; horizon 10, To 2, Ta 8 (diffusion_policy's robomimic
# transformer setting); 4 layers, n_emb 128 (the paper: 8 layers, n_emb 256); batch 64, no
# dropout; cosine over 20 epochs (~10k steps: the budget of every Can cell).
# Data: python -m sim_bridge_py collect --task can --episodes 200 --no-images
#         --out data/can_expert_200_lowdim.hdf5
name: can_lowdim_dp_transformer
seed: 42
dataset:
  path: data/can_expert_200_lowdim.hdf5
  layout: keys
  val_ratio: 0.02
  seed: 42
policy:
  task: robosuite_can_lowdim
  horizon: 10
  n_obs_steps: 2
  n_action_steps: 8
  action_dim: 7
  obs:
    low_dim:
      - {name: robot0_eef_pos, dim: 3}
      - {name: robot0_eef_quat, dim: 4}
      - {name: robot0_gripper_qpos, dim: 2}
      - {name: object, dim: 14}
  model:
    family: dp_transformer
    time_as_cond: true
    input_dim: 7
    output_dim: 7
    horizon: 10
    n_obs_steps: 2
    cond_dim: 23
    n_layer: 4
    n_head: 4
    n_emb: 128
    p_drop_emb: 0.0
    p_drop_attn: 0.0
    causal_attn: true
    n_cond_layers: 0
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
num_epochs: 20
checkpoint_every_epochs: 5
val_every_epochs: 1
log_every_steps: 10
