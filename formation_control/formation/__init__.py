"""A formation run: its scenario, its nodes' parameters and its offline closed loop.

Pure Python (no rclpy), above the core, the controllers and the plants.
"""
