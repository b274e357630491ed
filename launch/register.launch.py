"""Launch dbenet_register with the shipped parameters.

The node itself points Fast DDS at its large-data profile unless FASTRTPS_DEFAULT_PROFILES_FILE or
FASTDDS_DEFAULT_PROFILES_FILE is set (dbenet_ros.qos.use_large_data_profile).

    ros2 launch dbenet_ros register.launch.py points:=/kitti/velo/pointcloud
    ros2 launch dbenet_ros register.launch.py mode:=pair params_file:=/path/to/params.yaml
    ros2 launch dbenet_ros register.launch.py mode:=localize map_path:=/path/to/map_folder

The params file's jump gates (max_translation, max_rotation_deg) bound the deviation from the
sequential mode's motion prior; in pair mode there is no prior and they do not apply.
"""

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    share = Path(get_package_share_directory("dbenet_ros"))
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=str(share / "config" / "register_node.yaml"),
                              description="ROS 2 parameters file of dbenet_register"),
        DeclareLaunchArgument("mode", default_value="sequential", description="sequential, pair or localize"),
        DeclareLaunchArgument("map_path", default_value="", description="localize mode: a map folder of 'dbenet map'"),
        DeclareLaunchArgument("points", default_value="points", description="input cloud topic (sequential mode)"),
        DeclareLaunchArgument("source_points", default_value="source_points", description="pair mode source topic"),
        DeclareLaunchArgument("target_points", default_value="target_points", description="pair mode target topic"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="follow /clock (bag replay)"),
        Node(
            package="dbenet_ros",
            executable="register_node",
            name="dbenet_register",
            output="screen",
            parameters=[
                LaunchConfiguration("params_file"),
                {"mode": LaunchConfiguration("mode"), "map_path": LaunchConfiguration("map_path"),
                 "use_sim_time": LaunchConfiguration("use_sim_time")},
            ],
            remappings=[
                ("points", LaunchConfiguration("points")),
                ("source_points", LaunchConfiguration("source_points")),
                ("target_points", LaunchConfiguration("target_points")),
            ],
        ),
    ])
