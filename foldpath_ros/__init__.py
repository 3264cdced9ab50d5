"""
foldpath_ros: FoldPath spray-painting path generation, served as a ROS 2 node.

The pipeline reads in the folder names: ``data`` -> ``model`` -> ``train`` -> ``metrics``
offline; at run time ``planner`` (:class:`~foldpath_ros.planner.Planner`: cloud in, plan
out) runs the network and then ``execution`` (filter, order, retime). The core is free of
ROS; only :mod:`foldpath_ros.ros` imports rclpy and ament packages.
"""

__version__ = '0.1.0'
