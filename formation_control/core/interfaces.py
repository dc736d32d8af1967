"""The names the nodes and tools agree on: topics, message types, node names, time modes.

One place for the strings of doc/design.md §3, so that a node, the orchestrator's graph
checks, the recorder and the bag analysis cannot drift apart. Pure (no rclpy).
"""

NS_PER_S = 1_000_000_000

# time modes of the nodes (formation-run adds 'offline', which runs no node)
MODES = ('lockstep', 'realtime')

# node names (each robot's controllers live in the robot's namespace)
FOLLOWER_NODE = 'follower_controller'
LEADER_NODE = 'leader_trajectory'
SIM_NODES = {'unicycle': 'unicycle_sim', 'mujoco': 'mujoco_sim'}   # plant -> node name

# per-robot topics, relative to the robot's namespace
ODOM_TOPIC = 'odom'
COMMAND_TOPICS = ('cmd_accel', 'cmd_vel')
PATH_TOPIC = 'path'
# a follower's controller internals, each a Vector3Stamped under formation/
FORMATION_TOPICS = ('measured', 'desired', 'error', 'sliding', 'disturbance_estimate')
SATURATION_TOPIC = 'formation/saturation'

# global topics and services
CLOCK_TOPIC = '/clock'
START_SERVICE = '/unicycle_sim/start'
MIN_DISTANCE_TOPIC = '/unicycle_sim/min_distance'
MUJOCO_MIN_DISTANCE_TOPIC = '/mujoco_sim/min_distance'
IGNORED_TOPICS = ('/rosout', '/parameter_events')   # every rclpy node publishes these
# rmw's name for an endpoint whose node is not known yet (discovery shows endpoints first)
UNKNOWN_NODE_NAME = '_NODE_NAME_UNKNOWN_'

# message types as rosbag2 names them
ODOM_TYPE = 'nav_msgs/msg/Odometry'
ACCEL_TYPE = 'geometry_msgs/msg/AccelStamped'
TWIST_TYPE = 'geometry_msgs/msg/TwistStamped'
VECTOR_TYPE = 'geometry_msgs/msg/Vector3Stamped'
CLOCK_TYPE = 'rosgraph_msgs/msg/Clock'
PATH_TYPE = 'nav_msgs/msg/Path'
