"""Analysis: recorded runs read from bags into series, metrics, figures, CSV, HTML (no rclpy)."""
