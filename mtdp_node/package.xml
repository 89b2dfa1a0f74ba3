<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>mtdp_node</name>
  <version>0.1.0</version>
  <description>MTDP / MUDP / Diffusion Policy inference node (Rust, ros2-client): serves a checkpoint in a receding-horizon loop.</description>
  <maintainer email="dev@mtdp.dev">MTDP developers</maintainer>
  <license>Apache-2.0</license>

  <!-- The messages are mirrored in Rust (msg_bridge): no build dependency on their packages.
       At run time they are needed by peers and by `ros2 topic echo`. -->
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <export>
    <build_type>ament_cargo</build_type>
  </export>
</package>
