"""Message definitions of ``posegraph_msgs``, embedded so bags can store the types.

``rosbags`` writes a bag's schemas from its typestore, and no ROS 2 Jazzy
typestore knows this project's own interfaces; :func:`register_posegraph_types`
adds them. The text is a verbatim copy of ``posegraph_msgs/msg/*.msg`` (a test
compares the two and the resulting type hash with ``tools/interface_hashes.json``),
because at run time the interface package's sources need not be on disk.
"""

from __future__ import annotations

from typing import Any

LOOP_CLOSURE = "posegraph_msgs/msg/LoopClosure"
LOOP_CLOSURE_DECISION = "posegraph_msgs/msg/LoopClosureDecision"

LOOP_CLOSURE_MSG = """\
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
"""

LOOP_CLOSURE_DECISION_MSG = """\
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
"""

# Type name -> ``.msg`` text of every message of posegraph_msgs (dependencies first).
MESSAGE_DEFINITIONS: dict[str, str] = {
    LOOP_CLOSURE: LOOP_CLOSURE_MSG,
    LOOP_CLOSURE_DECISION: LOOP_CLOSURE_DECISION_MSG,
}


def register_posegraph_types(typestore: Any) -> None:
    """Add the posegraph_msgs messages to a rosbags typestore (idempotent).

    Args:
        typestore: a ``rosbags.typesys`` store whose standard types include
            ``builtin_interfaces`` and ``geometry_msgs`` (any ROS 2 store).
    """
    from rosbags.typesys import get_types_from_msg

    types: dict[str, Any] = {}
    for name, text in MESSAGE_DEFINITIONS.items():
        if name not in typestore.fielddefs:
            types.update(get_types_from_msg(text, name))
    if types:
        typestore.register(types)
