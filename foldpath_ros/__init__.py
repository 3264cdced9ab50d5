"""
foldpath_ros: FoldPath spray-painting path generation, served as a ROS 2 node.

The core (network, data, metrics, retiming, ordering, :class:`~foldpath_ros.planner.Planner`)
is free of ROS; only :mod:`foldpath_ros.ros` imports rclpy.
"""

__version__ = '0.1.0'
