# robosuite Lift (Panda, OSC_POSE delta actions, 7-D) from images + proprioception with the
# mtdp network, sized for CPU training: both cameras (agentview, robot0_eye_in_hand) at 64x64
# (random 58x58 crops in training, center crops in evaluation), each through its own
# ResNet-18 GN trunk at a quarter width (obs.vision.width 16: 0.7 M parameters per camera;
# one training worker: width 32 15 samples/s here, width 16 32; two workers: width 16 70)
# + SpatialSoftmax(32) -> 64 features
# per camera, plus eef position (3), eef quaternion (4) and gripper fingers (2): cond 137 per
# step; horizon 10, To 2, Ta 8 (diffusion_policy's transformer robomimic setting); 4 layers,
# n_emb 128; batch 32 (more updates per CPU hour), 35 epochs (~8k steps, ~65 min here with the
# two data-parallel workers).
# Data: python -m sim_bridge_py collect --task lift --config config/sim/lift_64.yaml
#         --episodes 150 --out data/lift_expert_150_64.hdf5
name: robosuite_lift_image_mtdp
seed: 42
dataset:
  path: data/lift_expert_150_64.hdf5
  layout: keys
  val_ratio: 0.02
  seed: 42
policy:
  task: robosuite_lift_image
  horizon: 10
  n_obs_steps: 2
  n_action_steps: 8
  action_dim: 7
  obs:
    cameras:
      - {name: agentview_image, height: 64, width: 64, crop: [58, 58]}
      - {name: robot0_eye_in_hand_image, height: 64, width: 64, crop: [58, 58]}
    low_dim:
      - {name: robot0_eef_pos, dim: 3}
      - {name: robot0_eef_quat, dim: 4}
      - {name: robot0_gripper_qpos, dim: 2}
    vision:
      norm: group_norm
      width: 16
      pool: {type: spatial_softmax, num_keypoints: 32, out_dim: 64}
  model:
    family: mtdp
    variant: m_self_attention
    input_dim: 7
    output_dim: 7
    horizon: 10
    n_obs_steps: 2
    cond_dim: 137
    n_layer: 4
    n_head: 4
    n_emb: 128
    p_drop_emb: 0.0
    p_drop_attn: 0.1
    causal_attn: true
    n_cond_layers: 0
  schedule:
    num_train_timesteps: 100
    beta_schedule: squaredcos_cap_v2
    clip_sample: true
    prediction_type: epsilon
  sampler:
    kind: ddim
    num_inference_steps: 10
    timestep_spacing: leading
normalizer: limits
optimizer:
  lr: 3.0e-4
  betas: [0.9, 0.95]
  weight_decay: 1.0e-3
lr_schedule: cosine
lr_warmup_steps: 300
ema:
  power: 0.75
  max_value: 0.9999
batch_size: 32
num_epochs: 35
checkpoint_every_epochs: 5
val_every_epochs: 1
log_every_steps: 10
