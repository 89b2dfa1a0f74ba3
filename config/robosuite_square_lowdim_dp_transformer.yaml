# mtdp_node parameters: robosuite square from low-dim state (eef pose, gripper, object state),
# DP-Transformer, DDPM 100 steps; the checkpoint is trained by config/train/square_lowdim_dp_transformer.yaml. The
# bridge side: config/sim/square_lowdim.yaml.
# Start: mtdp_node --ros-args --params-file config/robosuite_square_lowdim_dp_transformer.yaml
# Episodes: scripts/demo.sh --task square --params config/robosuite_square_lowdim_dp_transformer.yaml
#           --sim-config config/sim/square_lowdim.yaml --episodes 3
/**:
  ros__parameters:
    checkpoint: checkpoints/square_lowdim_dp_transformer.safetensors
    sampler: ddpm
    num_inference_steps: 100
    seed: 0
    control_rate_hz: 20.0
    image_topics: []
    proprio_topic: joint_states
    proprio_joint_names: [robot0_eef_pos_x, robot0_eef_pos_y, robot0_eef_pos_z, robot0_eef_quat_x, robot0_eef_quat_y, robot0_eef_quat_z, robot0_eef_quat_w, robot0_gripper_qpos_0, robot0_gripper_qpos_1, object_0, object_1, object_2, object_3, object_4, object_5, object_6, object_7, object_8, object_9, object_10, object_11, object_12, object_13]
    action_topic: ~/action_chunk
    action_joint_names: [robot0_eef_dpos_x, robot0_eef_dpos_y, robot0_eef_dpos_z, robot0_eef_drot_x, robot0_eef_drot_y, robot0_eef_drot_z, robot0_gripper]
    obs_max_age_s: 0.5
    image_qos_reliability: best_effort
    action_qos_reliability: reliable
