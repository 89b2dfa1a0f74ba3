# gym-pusht PushT-v0: camera `top` 96x96; state = kp0_x..kp8_y, agent_x, agent_y; actions action_x, action_y in [0, 512]
task: pusht
control_rate_hz: 10
max_steps: 300
env:
  render_size: 96
  camera: top
topics:   # relative names resolve under run --namespace (and ~ under --node-name)
  image: "{camera}/image_raw"       # one topic per camera, sensor_msgs/Image rgb8
  state: joint_states                # sensor_msgs/JointState, named positions
  action_chunk: "~/action_chunk"   # trajectory_msgs/JointTrajectory in
  reset_service: "~/reset"          # std_srvs/Trigger, called before each episode
  clock: /clock                      # rosgraph_msgs/Clock, only with --sim-time
qos:
  publish: {reliable: true, depth: 5}         # reliable writers match any reader
  action_chunk: {reliable: false, depth: 10}  # best-effort reader matches any writer
reset_timeout_s: 2.0
eval:
  n_episodes: 50
  start_seed: 100000
collect:
  start_seed: 0
