# mtdp_node parameters: robosuite can from low-dim state (eef pose, gripper, object state),
# MTDP-I: DDIM 60 steps with trailing spacing, the checkpoint of robosuite_can_lowdim_mtdp.yaml
# (trained by config/train/can_lowdim_mtdp.yaml). The bridge side: config/sim/can_lowdim.yaml.
# Start: mtdp_node --ros-args --params-file config/robosuite_can_lowdim_mtdp_i.yaml
# Episodes: scripts/demo.sh --task can --params config/robosuite_can_lowdim_mtdp_i.yaml
#           --sim-config config/sim/can_lowdim.yaml --episodes 3
/**:
  ros__parameters:
    checkpoint: checkpoints/can_lowdim_mtdp.safetensors
    sampler: ddim
    num_inference_steps: 60
    # trailing: the schedule-consistent DDIM (starts at t = 99); `leading` (diffusers' default,
    # the paper's setup) visits t = 59..0 only (docs/results.md, Table I)
    timestep_spacing: trailing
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
