"""The ROS 2 nodes of the formation: leader, follower controller and recorder."""
