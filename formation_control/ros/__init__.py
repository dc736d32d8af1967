"""ROS 2 glue shared by every node: message conversions, QoS, parameters and the node runtime."""
