"""Duck-typed conversions between ROS messages and core arrays (no rclpy import).

Readers take any object with the ROS field names (rclpy or rosbags messages);
builders take the message class to instantiate, so the same code writes rclpy
messages for the node and rosbags messages for bags.
"""

from msg_adapters.bulk import PoseArrays, odometry_arrays, pose_with_covariance_arrays
from msg_adapters.cdr import decode_odometry_cdr, encode_path_cdr
from msg_adapters.construct import field_class, make, set_rosbags_typestore
from msg_adapters.conversions import (
    NS_PER_SEC,
    AdapterError,
    ns_to_sec_nanosec,
    planar_block,
    planar_covariance,
    planar_to_covariance36,
    pose_msg_rpy,
    pose_msg_to_xyt,
    quaternion_to_rpy,
    quaternion_to_yaw,
    stamp_to_ns,
    stamps_to_ns,
    yaw_to_quaternion,
)
from msg_adapters.decoders import (
    REFUSAL_REASONS,
    Refused,
    read_loop_closure,
    read_odometry,
    read_odometry_cdr,
    read_pose_prior,
    read_typed_loop_closure,
)
from msg_adapters.definitions import LOOP_CLOSURE, register_posegraph_types
from msg_adapters.inputs import (
    LoopClosure,
    OdometrySample,
    PosePrior,
    loop_closure_from_msg,
    normalize_frame_id,
    odometry_from_msg,
    odometry_sample,
    parse_stamp_id,
    pose_prior_from_msg,
)
from msg_adapters.loop_closure_msg import loop_closure_from_typed_msg, typed_loop_closure_msg
from msg_adapters.marker_cdr import (
    encode_graph_markers_cdr,
    encode_pose_graph_markers_cdr,
    segments_xy,
)
from msg_adapters.navsatfix import GnssFix, navsatfix_from_msg
from msg_adapters.outputs import (
    MARKER_ACCEPTED,
    MARKER_ODOMETRY,
    MARKER_POSES,
    MARKER_REJECTED,
    build_diagnostic_array,
    build_graph_markers,
    build_odometry,
    build_path,
    build_pose_with_covariance,
    build_tf_message,
    build_transform,
    fill_pose,
    flatten_values,
    loop_closure_to_msg,
    make_header,
)

__all__ = [
    "LOOP_CLOSURE",
    "MARKER_ACCEPTED",
    "MARKER_ODOMETRY",
    "MARKER_POSES",
    "MARKER_REJECTED",
    "NS_PER_SEC",
    "REFUSAL_REASONS",
    "AdapterError",
    "GnssFix",
    "LoopClosure",
    "OdometrySample",
    "PoseArrays",
    "PosePrior",
    "Refused",
    "build_diagnostic_array",
    "build_graph_markers",
    "build_odometry",
    "build_path",
    "build_pose_with_covariance",
    "build_tf_message",
    "build_transform",
    "decode_odometry_cdr",
    "encode_graph_markers_cdr",
    "encode_path_cdr",
    "encode_pose_graph_markers_cdr",
    "field_class",
    "fill_pose",
    "flatten_values",
    "loop_closure_from_msg",
    "loop_closure_from_typed_msg",
    "loop_closure_to_msg",
    "make",
    "make_header",
    "navsatfix_from_msg",
    "normalize_frame_id",
    "ns_to_sec_nanosec",
    "odometry_arrays",
    "odometry_from_msg",
    "odometry_sample",
    "parse_stamp_id",
    "planar_block",
    "planar_covariance",
    "planar_to_covariance36",
    "pose_msg_rpy",
    "pose_msg_to_xyt",
    "pose_prior_from_msg",
    "pose_with_covariance_arrays",
    "quaternion_to_rpy",
    "quaternion_to_yaw",
    "read_loop_closure",
    "read_odometry",
    "read_odometry_cdr",
    "read_pose_prior",
    "read_typed_loop_closure",
    "register_posegraph_types",
    "segments_xy",
    "set_rosbags_typestore",
    "stamp_to_ns",
    "stamps_to_ns",
    "typed_loop_closure_msg",
    "yaw_to_quaternion",
]
