"""Simulator bridge for the MTDP policy node: PushT and robosuite over ROS 2 topics (rclpy or Cyclone DDS)."""

__version__ = "0.1.0"
