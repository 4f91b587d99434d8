"""The robot: the `Monitor` that both ROS nodes share (ticks, pace, recognisers, debug view, control), the
`NodeCore` over it (the frame slot, failure rules, pace and /diagnostics verdicts, what a node says), and the
ROS adapters over those: `ros1` and `ros2`. Only the adapter modules import ROS (rospy for ROS 1, rclpy for
ROS 2), and only here.

May import: `view`, `method`, `towers`, `frames`, `base`. Not `stored`: a node keeps no stored run.
"""
