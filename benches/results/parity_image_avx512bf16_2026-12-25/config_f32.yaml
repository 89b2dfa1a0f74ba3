name: pusht_image_small_mtdp
seed: 42
dataset:
  path: data/pusht_expert_50_64.zarr
  format: null
  layout: pusht_image
  action_key: null
  val_ratio: 0.02
  seed: 42
  max_train_episodes: null
policy:
  model:
    family: mtdp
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
    variant: m_self_attention
  schedule:
    num_train_timesteps: 100
    beta_start: 0.0001
    beta_end: 0.02
    beta_schedule: squaredcos_cap_v2
    clip_sample: true
    clip_sample_range: 1.0
    prediction_type: epsilon
    set_alpha_to_one: true
    steps_offset: 0
  sampler:
    kind: ddim
    num_inference_steps: 10
    timestep_spacing: leading
    eta: 0.0
  horizon: 10
  n_obs_steps: 2
  n_action_steps: 8
  action_dim: 2
  obs:
    cameras:
    - name: image
      height: 64
      width: 64
      crop:
      - 58
      - 58
    low_dim:
    - name: agent_pos
      dim: 2
    vision:
      norm: group_norm
      pool:
        type: spatial_softmax
        num_keypoints: 32
        out_dim: 64
      share_rgb_model: false
      width: 16
  task: pusht_image
normalizer: limits
optimizer:
  lr: 0.0003
  betas:
  - 0.9
  - 0.95
  eps: 1e-8
  weight_decay: 0.001
  grad_clip: null
lr_schedule: cosine
lr_warmup_steps: 300
ema:
  power: 0.75
  inv_gamma: 1.0
  min_value: 0.0
  max_value: 0.9999
  update_after_step: 0
use_ema: true
batch_size: 32
num_epochs: 12
max_steps: 1000
checkpoint_every_epochs: 1
val_every_epochs: 1
val_batches: 8
log_every_steps: 10
workers: 1
out_dir: /work/lp_f32
engine: fast
precision: f32
