"""`ros2 launch ros2/cookstate.launch.py model:=/path/to/model params:=ros2/cookstate.yaml image:=/camera/image_raw`

For robots with ROS 2's launch installed (ros-<distro>-launch-ros); not run in this repository's tests (there are
no wheels of launch): tests/ros2 start the node as this file does, from the same params file. The node runs the
`cookstate` on the PATH (the venv it was installed in, activated or on PATH). `respawn`: a node that ends with
exit 1 (frames that keep failing) is started again after `respawn_delay`; SIGINT at the launch's end stops it
cleanly (exit 0 within 3 s).
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess
from launch.substitutions import LaunchConfiguration


def generate_launch_description() -> LaunchDescription:
    arguments = [
        DeclareLaunchArgument("model", description="the model folder (cookstate export)"),
        DeclareLaunchArgument("params", default_value="ros2/cookstate.yaml", description="its params file"),
        DeclareLaunchArgument("image", default_value="/camera/image_raw", description="the camera topic"),
        DeclareLaunchArgument("transport", default_value="raw", description="raw or compressed"),
    ]
    # ExecuteProcess, not launch_ros's Node: cookstate is a pip-installed command, not a colcon package
    node = ExecuteProcess(
        cmd=[
            "cookstate",
            "ros2",
            LaunchConfiguration("model"),
            "--int8",
            "--transport",
            LaunchConfiguration("transport"),
            "--ros-args",
            "--params-file",
            LaunchConfiguration("params"),
            "-r",
            ["image:=", LaunchConfiguration("image")],
        ],
        output="screen",
        respawn=True,
        respawn_delay=2.0,
        sigterm_timeout="5",
    )
    return LaunchDescription([*arguments, node])
