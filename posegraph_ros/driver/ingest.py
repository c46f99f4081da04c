"""Whole messages into a Backend: ``msg_adapters`` reads them, the plain-value API takes them.

The one way in for every transport (the node, replay, ``bag_convert check``),
so all of them run the same checks: the adapters refuse what cannot be read
(counted through ``Backend.refuse``); the back end checks the rest (frames,
tilt, quaternion norm, covariance) on the values. Outside the back end: this
module imports ``msg_adapters``, the back end does not.
"""

from __future__ import annotations

from typing import Any

import msg_adapters as ma
from posegraph_ros.backend import Backend
from posegraph_ros.backend.status import LOOP_CLOSURE, ODOMETRY, POSE_PRIOR, Status


def add_odometry_msg(backend: Backend, msg: Any) -> Status:
    """Feed a ``nav_msgs/Odometry`` (rclpy or rosbags message)."""
    return _add_odometry(backend, ma.read_odometry(msg))


def add_odometry_cdr(backend: Backend, data: bytes) -> Status:
    """Feed a serialized ``nav_msgs/Odometry`` (a raw subscription's bytes).

    The same checks as :func:`add_odometry_msg` without building a message
    object (what lets the node ingest thousands of messages per second); the
    covariance is read only when the back end uses it (``covariance_mode: message``).
    """
    with_covariance = backend.config.covariance_mode == "message"
    return _add_odometry(backend, ma.read_odometry_cdr(data, with_covariance))


def _add_odometry(backend: Backend, sample: ma.OdometrySample | ma.Refused) -> Status:
    if isinstance(sample, ma.Refused):
        return backend.refuse(ODOMETRY, sample.reason, sample.detail)
    return backend.add_odometry(
        sample.stamp_ns,
        sample.pose_xyt,
        sample.cov_block_xyt,
        frame_id=sample.frame_id,
        child_frame_id=sample.child_frame_id,
        quaternion_xyzw=sample.quaternion_xyzw,
    )


def add_typed_loop_closure_msg(backend: Backend, msg: Any) -> Status:
    """Feed a ``posegraph_msgs/LoopClosure`` (topic, ``~/add_loop_closure`` or bag)."""
    return _add_loop_closure(backend, ma.read_typed_loop_closure(msg))


def add_loop_closure_msg(backend: Backend, msg: Any) -> Status:
    """Feed a loop closure in the ``nav_msgs/Odometry`` wire convention (doc/node.md)."""
    return _add_loop_closure(backend, ma.read_loop_closure(msg))


def _add_loop_closure(backend: Backend, closure: ma.LoopClosure | ma.Refused) -> Status:
    if isinstance(closure, ma.Refused):
        return backend.refuse(LOOP_CLOSURE, closure.reason, closure.detail)
    return backend.add_loop_closure(
        closure.stamp_i_ns,
        closure.stamp_j_ns,
        closure.z_xyt,
        closure.cov_block_xyt,
        quaternion_xyzw=closure.quaternion_xyzw,
        score=closure.score,
        source=closure.source,
    )


def add_pose_prior_msg(backend: Backend, msg: Any) -> Status:
    """Feed a ``geometry_msgs/PoseWithCovarianceStamped`` prior (must be in ``map_frame``)."""
    prior = ma.read_pose_prior(msg)
    if isinstance(prior, ma.Refused):
        return backend.refuse(POSE_PRIOR, prior.reason, prior.detail)
    return backend.add_pose_prior(
        prior.stamp_ns,
        prior.pose_xyt,
        prior.cov_block_xyt,
        frame_id=prior.frame_id,
        quaternion_xyzw=prior.quaternion_xyzw,
    )
