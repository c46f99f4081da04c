"""Duck-typed conversions between ROS messages and core arrays (no rclpy import)."""
