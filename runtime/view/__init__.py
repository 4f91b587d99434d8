"""The debug view: the picture of a frame with its regions and the recent curves of P(positive), SMA and threshold,
drawn the same for the ROS nodes' `~debug_image`, `run --overlay` and the lab's frame panel.

May import: `method`, `towers`, `frames`, `base`, OpenCV.
"""
