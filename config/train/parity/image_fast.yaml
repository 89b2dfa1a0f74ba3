# learning parity of the training engines (README, docs/learning_parity.png): the shipped config
# with another name and the engine / precision pinned
# PushT from images with the mtdp network, sized for CPU training (the paper-size image config,
# pusht_image_mtdp.yaml, trains at ~10 samples/s on two cores): camera `image` rendered at 64x64
# (random 58x58 crops in training, center crops in evaluation) through a ResNet-18 GN trunk at
# a quarter width (obs.vision.width 16) + SpatialSoftmax(32) -> 64 features, plus agent_pos (2):
# cond 66 per step; horizon 10, To 2, Ta 8; 4 layers, n_emb 128; batch 32.
# The DP-Transformer baseline, pusht_image_small_dp_transformer.yaml, differs only in `model`.
# Data: python -m sim_bridge_py collect --task pusht --config config/sim/pusht_64.yaml
#         --episodes 200 --out data/pusht_expert_200_64.zarr
name: parity_image_fast
seed: 42
dataset:
  path: data/pusht_expert_200_64.zarr
  layout: pusht_image
  val_ratio: 0.02
  seed: 42
policy:
  task: pusht_image
  horizon: 10
  n_obs_steps: 2
  n_action_steps: 8
  action_dim: 2
  obs:
    cameras:
      - {name: image, height: 64, width: 64, crop: [58, 58]}
    low_dim:
      - {name: agent_pos, dim: 2}
    vision:
      norm: group_norm
      width: 16
      pool: {type: spatial_softmax, num_keypoints: 32, out_dim: 64}
  model:
    family: mtdp
    variant: m_self_attention
    input_dim: 2
    output_dim: 2
    horizon: 10
    n_obs_steps: 2
    cond_dim: 66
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
num_epochs: 12
checkpoint_every_epochs: 1
val_every_epochs: 1
log_every_steps: 10
engine: fast
precision: auto
