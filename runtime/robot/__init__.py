"""The robot: the `Monitor` that both ROS nodes share (ticks, pace, recognisers, debug view, control), and the
ROS adapters over it. Only the adapter modules import ROS (rospy for ROS 1, rclpy for ROS 2), and only here.

May import: `view`, `method`, `towers`, `frames`, `base`. Not `stored`: a node keeps no stored run.
"""
