"""Leader-follower formation control (DIT-SMC with NDOB) of unicycle robots for ROS 2."""
