"""The frames inputs must carry, and the advice when an input never matches them.

Which frame is expected: ``odom_frame`` for odometry's ``header.frame_id``,
``base_frame`` for its ``child_frame_id``, ``map_frame`` for a prior.
``base_frame: ''`` means "the first accepted odometry message's
``child_frame_id``" (:class:`BaseFrameChoice`); the defaults stay REP-105's
``map`` / ``odom`` / ``base_link``.

When an input has had nothing but rejections and one more is dropped for its
frame, :func:`odometry_advice` / :func:`prior_advice` say which parameter to
set to which value (the frame seen); the back end's
:class:`~posegraph_ros.backend.inputs.Ledger` logs that once as an ERROR. A
loop closure's frame ids are its stamps (the wire convention), so the advice
for closures is about those ids (:func:`closure_id_advice`). No rclpy here.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from posegraph_ros.backend.config import BackendConfig


def bare_frame(frame_id: Any) -> str:
    """Frame name without surrounding blanks or a leading ``/`` ('' for a non-string)."""
    return frame_id.strip().lstrip("/") if isinstance(frame_id, str) else ""


@dataclass(frozen=True)
class Mismatch:
    """One message field whose frame is not the configured one.

    Attributes:
        field: the message field (``header.frame_id``, ``child_frame_id``).
        parameter: the parameter it is checked against (``odom_frame``...).
        configured: the parameter's value.
        seen: the frame the message states ('' = empty).
    """

    field: str
    parameter: str
    configured: str
    seen: str


def _mismatch(field: str, parameter: str, configured: str, seen: Any) -> Mismatch | None:
    bare = bare_frame(seen)
    return None if bare == bare_frame(configured) else Mismatch(field, parameter, configured, bare)


def odometry_mismatches(
    frame_id: Any, child_frame_id: Any, config: BackendConfig, base_frame: str | None
) -> list[Mismatch]:
    """Both odometry frames checked on their own (the rejection names only the first).

    Args:
        frame_id: the message's ``header.frame_id``; empty = not stated (matches).
        child_frame_id: its ``child_frame_id``; empty matches too.
        config: ``odom_frame``.
        base_frame: the expected body frame; None = any (``base_frame: ''``, none adopted yet).
    """
    found = []
    if bare_frame(frame_id):
        found.append(_mismatch("header.frame_id", "odom_frame", config.odom_frame, frame_id))
    if base_frame is not None and bare_frame(child_frame_id):
        found.append(_mismatch("child_frame_id", "base_frame", base_frame, child_frame_id))
    return [m for m in found if m is not None]


def prior_mismatch(frame_id: Any, config: BackendConfig) -> Mismatch:
    """The prior's frame against ``map_frame`` (a prior with an empty frame does not match)."""
    return Mismatch("header.frame_id", "map_frame", config.map_frame, bare_frame(frame_id))


def _quoted(frame: str) -> str:
    return f"'{frame}'" if frame else "empty"


def _settings(mismatches: list[Mismatch]) -> str:
    return " and ".join(f"{m.parameter}:={m.seen}" for m in mismatches)


def _counted(reason: str) -> str:
    return f"this error is logged once; the drops are counted as {reason}"


def odometry_advice(mismatches: list[Mismatch], received: int, reason: str) -> str:
    """ERROR text for odometry that never matched: the parameters to set and their values."""
    what = "; ".join(
        f"{m.field} is {_quoted(m.seen)}, not {m.parameter} {_quoted(m.configured)}"
        for m in mismatches
    )
    hint = ""
    if any(m.parameter == "base_frame" for m in mismatches):
        hint = ", or base_frame:='' to take it from the first odometry message"
    return (
        f"no odometry accepted yet ({received} received): this message's {what}; "
        f"set {_settings(mismatches)}{hint} ({_counted(reason)})"
    )


def prior_advice(mismatch: Mismatch, received: int, reason: str) -> str:
    """ERROR text for pose priors that never matched ``map_frame``."""
    head = (
        f"no pose prior accepted yet ({received} received): this prior's header.frame_id "
        f"is {_quoted(mismatch.seen)}, not map_frame "
        f"{_quoted(mismatch.configured)}; "
    )
    if not mismatch.seen:
        fix = f"a prior must state its frame: send it with header.frame_id '{mismatch.configured}'"
    else:
        fix = (
            f"set map_frame:={mismatch.seen} if '{mismatch.seen}' is your fixed world frame "
            "(the Path, ~/pose and the map->odom transform are then published in it), "
            f"else transform the priors into '{mismatch.configured}' before sending them or "
            f"give that frame's static pose: prior_frames:=['{mismatch.seen} X Y YAW']"
        )
    return f"{head}{fix} ({_counted(reason)})"


def closure_id_advice(detail: str, received: int, reason: str) -> str:
    """ERROR text for loop closures whose frame ids are not stamps (the wire convention)."""
    return (
        f"no loop closure accepted yet ({received} received): this closure's {detail}; "
        "a loop closure on nav_msgs/Odometry carries its stamps in the frame ids "
        "(header.frame_id = stamp i, child_frame_id = stamp j, decimal ns: doc/node.md, "
        f"'Loop closures on the wire'; {_counted(reason)})"
    )


class BaseFrameChoice:
    """The expected ``child_frame_id`` of odometry: ``base_frame``, or adopted when it is ''.

    Adopted from the first accepted odometry message with a non-empty
    ``child_frame_id`` and kept for the process (a reset of the graph keeps it:
    the robot did not change).
    """

    def __init__(self) -> None:
        """Nothing adopted yet."""
        self.adopted: str | None = None

    def expected(self, config: BackendConfig) -> str | None:
        """The body frame to check against; None = accept any (nothing adopted yet)."""
        return config.base_frame if config.base_frame else self.adopted

    def note_accepted(
        self, child_frame_id: Any, config: BackendConfig, log: logging.Logger
    ) -> None:
        """Adopt the frame of an accepted message when ``base_frame`` is '' and none is yet."""
        if config.base_frame or self.adopted is not None:
            return
        bare = bare_frame(child_frame_id)
        if bare:
            self.adopted = bare
            log.info(
                f"base_frame is '': using child_frame_id '{bare}' of the first odometry "
                "message; odometry with another child_frame_id is dropped (wrong_child_frame)"
            )
