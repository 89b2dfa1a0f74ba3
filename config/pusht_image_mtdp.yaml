# mtdp_node parameters: PushT from images (camera top at 64x64 + agent_pos), mtdp, DDPM 100 steps
# Trained by config/train/pusht_image_small_mtdp.yaml; the bridge must render 64x64 frames:
#   python -m sim_bridge_py run --task pusht --config config/sim/pusht_64.yaml
# Start: mtdp_node --ros-args --params-file config/pusht_image_mtdp.yaml
# (or: ros2 run mtdp_node mtdp_node --ros-args --params-file config/pusht_image_mtdp.yaml)
/**:
  ros__parameters:
    checkpoint: checkpoints/pusht_image_mtdp.safetensors
    sampler: ddpm
    num_inference_steps: 100
    seed: 0
    control_rate_hz: 10.0
    image_topics: [top/image_raw]
    proprio_topic: joint_states
    proprio_joint_names: [agent_x, agent_y]
    action_topic: ~/action_chunk
    action_joint_names: [action_x, action_y]
    obs_max_age_s: 0.5
    image_qos_reliability: best_effort
    action_qos_reliability: reliable
