"""Starts the mtdp_node policy node and the simulator bridge.

    ros2 launch launch/mtdp_sim.launch.py params_file:=config/pusht_lowdim_mtdp.yaml task:=pusht

Arguments: `params_file` (the node's parameter file; default: the installed
`share/mtdp_node/config/pusht_lowdim_mtdp.yaml`), `task` (the bridge's task: pusht, lift,
can, square, tool_hang, transport), `episodes`, `node_exe` (the node binary; default: the
installed `lib/mtdp_node/mtdp_node`, i.e. `ros2 run mtdp_node mtdp_node`).
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution, PythonExpression
from launch_ros.substitutions import FindPackageShare


def generate_launch_description():
    params_file = LaunchConfiguration("params_file")
    task = LaunchConfiguration("task")
    episodes = LaunchConfiguration("episodes")
    node_exe = LaunchConfiguration("node_exe")
    use_installed = PythonExpression(["'", node_exe, "' == ''"])
    return LaunchDescription([
        DeclareLaunchArgument(
            "params_file",
            default_value=PathJoinSubstitution([FindPackageShare("mtdp_node"), "config", "pusht_lowdim_mtdp.yaml"]),
        ),
        DeclareLaunchArgument("task", default_value="pusht"),
        DeclareLaunchArgument("episodes", default_value="50"),
        DeclareLaunchArgument("node_exe", default_value=""),
        # the node, installed by colcon (ament_cargo) ...
        ExecuteProcess(
            cmd=["ros2", "run", "mtdp_node", "mtdp_node", "--ros-args", "--params-file", params_file],
            output="screen",
            condition=IfCondition(use_installed),
        ),
        # ... or a binary given explicitly (e.g. target/release/mtdp_node)
        ExecuteProcess(
            cmd=[node_exe, "--ros-args", "--params-file", params_file],
            output="screen",
            condition=UnlessCondition(use_installed),
        ),
        # the simulator bridge (Python package sim_bridge_py)
        ExecuteProcess(
            cmd=["python3", "-m", "sim_bridge_py", "run", "--task", task, "--episodes", episodes,
                 "--wait-for-node", "30"],
            output="screen",
        ),
    ])
