# mtdp_node parameters: PushT image (camera top 96x96 + agent_pos), dp_transformer, DDIM 10 steps (latency benchmark config)
# Start: mtdp_node --ros-args --params-file config/pusht_image_dp_transformer_ddim10.yaml
# (or: ros2 run mtdp_node mtdp_node --ros-args --params-file config/pusht_image_dp_transformer_ddim10.yaml)
/**:
  ros__parameters:
    checkpoint: checkpoints/pusht_image_dp_transformer.safetensors
    sampler: ddim
    num_inference_steps: 10
    timestep_spacing: trailing
    seed: 0
    control_rate_hz: 10.0
    image_topics: [/top/image_raw]
    proprio_topic: /joint_states
    proprio_joint_names: [agent_x, agent_y]
    action_topic: ~/action_chunk
    action_joint_names: [action_x, action_y]
    obs_max_age_s: 0.5
    image_qos_reliability: best_effort
    action_qos_reliability: reliable
