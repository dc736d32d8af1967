"""Robot models the simulators step: the unicycle, the MuJoCo base, the base guard.

Pure Python (no rclpy); the simulator nodes in sim_nodes/ and the offline loop both use them.
"""
