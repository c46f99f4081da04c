# The back end's decision on one loop closure, as published on
# ~/loop_closures/accepted (accepted true) and ~/loop_closures/rejected.

# The closure as the back end saw it: stamps, pose, score and source as
# received; the covariance as used (the configured default when the input
# stated none; as received when it was rejected before that). A closure that
# could not be read has a zero stamp_i (and, in the nav_msgs/Odometry
# convention, stamp_j taken from header.stamp and the pose as received).
LoopClosure loop_closure

# True when the closure is a factor of the graph.
bool accepted

# "ok" when accepted, else why it was rejected: the same word as the
# diagnostics counter rejected.loop_closure.<reason> (for example chi2_gate,
# queue_timeout, before_first_pose, malformed_id, stamp_order).
string reason
