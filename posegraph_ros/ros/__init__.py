"""The rclpy node, its outputs, parameters and services, and the DDS record/play tools."""
