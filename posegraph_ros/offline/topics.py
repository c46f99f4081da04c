"""Topic names as the tools compare them: resolved in the root namespace."""

from __future__ import annotations


def absolute_topic(topic: str) -> str:
    """``topic`` resolved in the root namespace, as the node resolves its relative names.

    ``odom``, ``/odom`` and `` odom `` (white space around a YAML or command-line
    value, never part of a ROS name) are one topic: ``/odom``.
    """
    topic = topic.strip()
    return topic if topic.startswith("/") else f"/{topic}"
