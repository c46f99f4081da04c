"""The one driver of a Backend (whole messages in, no rclpy): session and intake."""
