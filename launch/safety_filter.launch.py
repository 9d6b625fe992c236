"""``ros2 launch plcbf_ros safety_filter.launch.py``: the safety filter beside your planner and robot.

Arguments (``name:=value``): ``params_file`` (default: the package's config/double_integrator.yaml;
give your own), ``namespace`` (default none), and one remapping per topic the node uses, each
defaulting to the node's own name: ``state``, ``obstacles``, ``friction``, ``nominal_cmd``,
``nominal_plan``, ``nominal_path``, ``cmd``. Example, a planner publishing /planner/cmd and a robot
listening on /base/cmd::

    ros2 launch plcbf_ros safety_filter.launch.py params_file:=/path/to/my_robot.yaml \\
        nominal_cmd:=/planner/cmd cmd:=/base/cmd state:=/base/joint_states

A relative ``library_file`` in the params file is looked up beside it only with ``config_dir`` set
(rclpy does not tell a node its params file); the shipped libraries resolve from the package share.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

TOPICS = ("state", "obstacles", "friction", "nominal_cmd", "nominal_plan", "nominal_path", "cmd")


def generate_launch_description():
    default_params = PathJoinSubstitution([FindPackageShare("plcbf_ros"), "config", "double_integrator.yaml"])
    args = [DeclareLaunchArgument("params_file", default_value=default_params,
                                  description="safety_filter parameters file"),
            DeclareLaunchArgument("namespace", default_value="", description="namespace of the node")]
    args += [DeclareLaunchArgument(t, default_value=t, description=f"the topic the node's `{t}` is remapped to")
             for t in TOPICS]
    node = Node(package="plcbf_ros", executable="safety_filter", name="safety_filter",
                namespace=LaunchConfiguration("namespace"), output="screen", emulate_tty=True,
                parameters=[LaunchConfiguration("params_file")],
                remappings=[(t, LaunchConfiguration(t)) for t in TOPICS])
    return LaunchDescription([*args, node])
