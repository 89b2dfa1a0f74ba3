# mtdp_node parameters: robosuite can (image), MTDP, DDPM 100 steps
# Start: mtdp_node --ros-args --params-file config/robosuite_can_mtdp.yaml
# (or: ros2 run mtdp_node mtdp_node --ros-args --params-file config/robosuite_can_mtdp.yaml)
/**:
  ros__parameters:
    checkpoint: checkpoints/robosuite_can_image_mtdp.safetensors
    sampler: ddpm
    num_inference_steps: 100
    seed: 0
    control_rate_hz: 20.0
    image_topics: [agentview/image_raw, robot0_eye_in_hand/image_raw]
    proprio_topic: joint_states
    proprio_joint_names: [robot0_eef_pos_x, robot0_eef_pos_y, robot0_eef_pos_z, robot0_eef_quat_x, robot0_eef_quat_y, robot0_eef_quat_z, robot0_eef_quat_w, robot0_gripper_qpos_0, robot0_gripper_qpos_1]
    action_topic: ~/action_chunk
    action_joint_names: [robot0_eef_dpos_x, robot0_eef_dpos_y, robot0_eef_dpos_z, robot0_eef_drot_x, robot0_eef_drot_y, robot0_eef_drot_z, robot0_gripper]
    obs_max_age_s: 0.5
    image_qos_reliability: best_effort
    action_qos_reliability: reliable
