"""The ROS 2 tests' fixtures (ros2world.py: the environment every ROS 2 process of these tests runs with)."""

from ros2world import ros2, tiny_folder  # noqa: F401  (fixtures)
