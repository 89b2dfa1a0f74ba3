# mtdp_node parameters: PushT low-dim, mtdp-I (DDIM 60 steps, same checkpoint as mtdp)
# Start: mtdp_node --ros-args --params-file config/pusht_lowdim_mtdp_i.yaml
# (or: ros2 run mtdp_node mtdp_node --ros-args --params-file config/pusht_lowdim_mtdp_i.yaml)
/**:
  ros__parameters:
    checkpoint: checkpoints/pusht_lowdim_mtdp.safetensors
    sampler: ddim
    num_inference_steps: 60
    # trailing: the schedule-consistent DDIM (starts at t = 99); `leading` is diffusers' default,
    # the paper's setup, which visits t = 59..0 only: 0.321 against 0.555 over the 50 test
    # seeds (README, DDIM steps and timestep spacing)
    timestep_spacing: trailing
    seed: 0
    control_rate_hz: 10.0
    image_topics: []
    proprio_topic: joint_states
    proprio_joint_names: [kp0_x, kp0_y, kp1_x, kp1_y, kp2_x, kp2_y, kp3_x, kp3_y, kp4_x, kp4_y, kp5_x, kp5_y, kp6_x, kp6_y, kp7_x, kp7_y, kp8_x, kp8_y, agent_x, agent_y]
    action_topic: ~/action_chunk
    action_joint_names: [action_x, action_y]
    obs_max_age_s: 0.5
    image_qos_reliability: best_effort
    action_qos_reliability: reliable
