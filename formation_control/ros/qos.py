"""The QoS profiles of this package's topics (rclpy QoSProfile objects).

State, command and formation topics use ``STATE_QOS``; the controllers read odometry with
``INPUT_QOS`` (lockstep) or one of the realtime odometry profiles, picked by the
``odom_reliability`` parameter (formation_control.ros.odometry.declare_odom_qos).
"""

from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

# State, command and formation topics: reliable, keep-last. The depth is how far a slow reader
# (the recorder on a busy machine) may lag behind before a reliable writer drops a message it
# never acknowledged: 20000 samples (200 s at 100 Hz) instead of the usual 10, because 1000 lost
# messages with 10 followers in lockstep (about 10,000 messages/s) under load; about 4 % more
# memory.
STATE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=20000,
                       reliability=ReliabilityPolicy.RELIABLE)
# Controllers' subscriptions: only the latest odometry matters to them.
INPUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                       reliability=ReliabilityPolicy.RELIABLE)
# Realtime odometry subscriptions with odom_reliability best_effort: they match reliable
# publishers and the best-effort (sensor-data QoS) ones robot drivers use, which a reliable
# reader ignores. Not the default: a best-effort reader of a reliable writer gets no
# retransmissions, which under load costs re-convergence after a respawn.
BEST_EFFORT_ODOM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                                  reliability=ReliabilityPolicy.BEST_EFFORT)
# Realtime odometry subscriptions (reliable): the control timer uses only the newest sample, so
# a flood's surplus is overwritten in the reader's history (depth 1) instead of being taken.
REALTIME_ODOM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                               reliability=ReliabilityPolicy.RELIABLE)
ODOM_RELIABILITY = ('reliable', 'best_effort')
