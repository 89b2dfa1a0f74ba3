# diffusion_policy's lowdim PushT task (9 keypoints x 2 + agent_pos = 20 values; action 2;
# horizon 16, To 2, Ta 8) with the dp_unet network (ConditionalUnet1D, FiLM scale + bias, the
# observations as global condition: To x 20 = 40) at a CPU size: down_dims 64/128/256 (the
# paper's lowdim UNet is 256/512/1024), kernel 5, 8 groups, step embedding 128; batch 64.
# Optimizer as diffusion_policy's UNet workspace: AdamW lr 1e-4, betas 0.95 / 0.999, weight
# decay 1e-6. The Table II size (a quarter of the paper's 256/512/1024, as MTDP's 4 x 128 halves its
# 8 x 256), batch and budget as the PushT MTDP run (14,167 steps of 64); the MUDP
# counterpart is pusht_lowdim_mudp.yaml (only `model` differs).
# Data: python -m sim_bridge_py collect --task pusht --episodes 200 --out data/pusht_expert_200.zarr
name: pusht_lowdim_dp_unet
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
    family: dp_unet
    input_dim: 2
    global_cond_dim: 40
    n_obs_steps: 2
    diffusion_step_embed_dim: 128
    down_dims: [64, 128, 256]
    kernel_size: 5
    n_groups: 8
    cond_predict_scale: true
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
  lr: 1.0e-4
  betas: [0.95, 0.999]
  weight_decay: 1.0e-6
lr_schedule: cosine
lr_warmup_steps: 500
ema:
  power: 0.75
  max_value: 0.9999
batch_size: 64
num_epochs: 100
checkpoint_every_epochs: 5
val_every_epochs: 1
log_every_steps: 10
