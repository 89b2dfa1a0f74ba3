# robosuite PickPlaceCan (Panda, OSC_POSE delta actions, 7-D) from low-dim state with
# the mudp network (the DP-UNet whose down / up stages carry a Modulated Attention block, m_self_attention)
# at the PushT Table II size (down_dims 64/128/256, kernel 5, 8 groups, step embedding 128) and
# diffusion_policy's UNet optimizer (AdamW 1e-4, betas 0.95 / 0.999, decay 1e-6); the state of
# can_lowdim_mtdp.yaml (23 per step, global condition To x 23 = 46); horizon 16, To 2, Ta 8
# (diffusion_policy's robomimic UNet setting); batch 64, 20 epochs as the transformer rows.
# Data: python -m sim_bridge_py collect --task can --episodes 200 --no-images
#         --out data/can_expert_200_lowdim.hdf5
name: can_lowdim_mudp
seed: 42
dataset:
  path: data/can_expert_200_lowdim.hdf5
  layout: keys
  val_ratio: 0.02
  seed: 42
policy:
  task: robosuite_can_lowdim
  horizon: 16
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
    family: mudp
    input_dim: 7
    global_cond_dim: 46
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
num_epochs: 20
checkpoint_every_epochs: 5
val_every_epochs: 1
log_every_steps: 10
