# diffusion_policy's PushT image task with the paper's image-config mtdp network: camera
# `image` 96x96 (random 84x84 crop in training, center crop in evaluation) through ResNet-18
# (GroupNorm) + SpatialSoftmax(32) -> 64 features, plus agent_pos (2) = 66 per step; horizon 10,
# To 2, Ta 8; 8 layers, n_emb 256, 4 heads, attention dropout 0.3; batch 64.
# Data: python -m sim_bridge_py collect --task pusht --episodes 200 --out data/pusht_expert_200.zarr
name: pusht_image_mtdp
seed: 42
dataset:
  path: data/pusht_expert_200.zarr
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
      - {name: image, height: 96, width: 96, crop: [84, 84]}
    low_dim:
      - {name: agent_pos, dim: 2}
    vision:
      norm: group_norm
      pool: {type: spatial_softmax, num_keypoints: 32, out_dim: 64}
  model:
    family: mtdp
    variant: m_self_attention
    input_dim: 2
    output_dim: 2
    horizon: 10
    n_obs_steps: 2
    cond_dim: 66
    n_layer: 8
    n_head: 4
    n_emb: 256
    p_drop_emb: 0.0
    p_drop_attn: 0.3
    causal_attn: true
    n_cond_layers: 0
  sampler:
    kind: ddim
    num_inference_steps: 16
normalizer: limits
optimizer:
  lr: 1.0e-4
  betas: [0.9, 0.95]
  weight_decay: 1.0e-3
lr_schedule: cosine
lr_warmup_steps: 1000
ema:
  power: 0.75
  max_value: 0.9999
batch_size: 64
num_epochs: 100
checkpoint_every_epochs: 5
val_every_epochs: 1
log_every_steps: 1
