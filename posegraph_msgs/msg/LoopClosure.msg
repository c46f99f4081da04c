# A loop closure: the pose of state j measured in the frame of state i.
#
# A state is the robot's base frame at an instant; the back end finds it by its
# stamp (the keyframe with that stamp, else the nearest within its tolerance,
# else a pose interpolated from the buffered odometry). Both stamps are on the
# clock of the odometry (the same clock as its header stamps).

# Time of the older state i.
builtin_interfaces/Time stamp_i

# Time of the newer state j; must be later than stamp_i.
builtin_interfaces/Time stamp_j

# Pose of state j expressed in the frame of state i (the planar part x, y, yaw
# is used), with its 6x6 row-major covariance in frame i, in the order
# (x, y, z, roll, pitch, yaw); entries 0, 1, 5 of each row/column (x, y, yaw)
# are used. All zeros, or a zero or negative variance of x, y or yaw, means
# "unknown": the back end applies its configured default.
geometry_msgs/PoseWithCovariance pose

# True when score carries a value; false leaves score unused.
bool has_score

# The front end's confidence in this closure (for example a scan-matching
# fitness or an inlier ratio), on the front end's own scale. Logged and echoed;
# the back end's outlier gating does not depend on it.
float64 score

# What produced the closure, for logs and the accepted/rejected echoes: a front
# end or method name such as "scan_matcher", "place_recognition" or "manual".
# May be empty.
string source
