# robosuite PickPlaceCan, Panda, OSC_POSE delta; cameras agentview, robot0_eye_in_hand 84x84
task: can
control_rate_hz: 20
max_steps: 400
env:
  cameras: [agentview, robot0_eye_in_hand]
  image_size: 84
  object_state: false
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
