# Table III (the Modulated Attention ablation): config/train/pusht_lowdim_mtdp.yaml with the
# variant dit_self_attention; the same data, size, seed and budget (14,167 steps of batch 64).
# diffusion_policy's lowdim PushT task (9 keypoints x 2 + agent_pos = 20 values; action 2;
# horizon 16, To 2, Ta 8) with the mtdp network, sized for CPU training (4 layers, n_emb 128;
# the paper uses 8 layers, n_emb 256; batch 64 and no dropout for more updates per CPU hour). Data: python -m sim_bridge_py collect --task pusht
# --episodes 200 --out data/pusht_expert_200.zarr
name: pusht_lowdim_mtdp_dit_self_attention
seed: 42
dataset:
  path: data/pusht_expert_200.zarr
  layout: pusht_lowdim
  val_ratio: 0.02
  seed: 42
policy:
  task: pusht_lowdim
  horizon: 16
  n_obs_steps: 2
  n_action_steps: 8
  action_dim: 2
  obs:
    low_dim:
      - {name: obs, dim: 20}
  model:
    family: mtdp
    variant: dit_self_attention
    input_dim: 2
    output_dim: 2
    horizon: 16
    n_obs_steps: 2
    cond_dim: 20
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
    kind: ddim
    num_inference_steps: 16
    timestep_spacing: leading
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
num_epochs: 100
# the budget of the shipped m_self_attention run: the cosine schedule spans 100 epochs, training
# stops at step 14,167 (37.6 epochs)
max_steps: 14167
checkpoint_every_epochs: 5
val_every_epochs: 1
log_every_steps: 10
