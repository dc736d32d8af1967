"""The pure core (no rclpy): geometry, observer, follower step, trajectories, scenarios."""
