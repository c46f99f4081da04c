"""posegraph_ros: a 2D pose-graph SLAM back end for ROS 2 Jazzy."""

__version__ = "0.1.0"
