"""Bring up posegraph_node as a managed (lifecycle) node.

    ros2 launch posegraph_ros posegraph.launch.py [params_file:=FILE] [use_sim_time:=true]
        [namespace:=robot1] [remappings:="odom:=/wheel/odom loop_closures:=/lc"]
        [autostart:=false]

params_file: a ROS 2 parameter file (default: the installed config/posegraph.yaml).
Its ``ros__parameters`` under ``posegraph_node`` (any namespace prefix) or
``/**`` are passed to the node, so one file works under any namespace.
autostart: true drives the node through configure, then activate once it is
inactive; false leaves it unconfigured for a lifecycle manager (for example
nav2_lifecycle_manager). The node's own ``autostart`` parameter is set false
either way, since this file (or the manager) does the transitions.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml
from launch import LaunchContext, LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
from launch.events import matches_action
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import LifecycleNode
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState
from launch_ros.substitutions import FindPackageShare
from lifecycle_msgs.msg import Transition

PACKAGE = "posegraph_ros"
EXECUTABLE = "posegraph_node"
NODE_NAME = "posegraph_node"
_TRUE = ("true", "1", "yes", "on")
_FALSE = ("false", "0", "no", "off")


def _flag(name: str, text: str) -> bool:
    """Launch argument text -> bool; anything but a boolean word is an error."""
    value = text.strip().lower()
    if value not in _TRUE + _FALSE:
        raise ValueError(f"launch argument {name}:={text!r} is not true or false")
    return value in _TRUE


def parse_remappings(text: str) -> list[tuple[str, str]]:
    """``"a:=b, c:=d"`` (blanks or commas between pairs) -> ``[("a", "b"), ("c", "d")]``.

    Raises:
        ValueError: a pair without ``:=`` or with an empty side.
    """
    pairs = []
    for entry in (e for e in re.split(r"[\s,]+", text.strip()) if e):
        old, sep, new = entry.partition(":=")
        if not sep or not old or not new:
            raise ValueError(f"launch argument remappings: {entry!r} is not of the form old:=new")
        pairs.append((old, new))
    return pairs


def node_parameters(params_file: str) -> dict[str, Any]:
    """The node's ``ros__parameters`` of a parameter file (``/**`` first, then the node's key).

    Raises:
        ValueError: the file holds no parameters for this node.
    """
    doc = yaml.safe_load(Path(params_file).read_text()) or {}
    out: dict[str, Any] = {}
    keys = [k for k in doc if k in ("/**", "**")]
    keys += [k for k in doc if str(k).rstrip("/").rsplit("/", 1)[-1] == NODE_NAME]
    for key in keys:
        out.update((doc[key] or {}).get("ros__parameters", {}))
    if not keys:
        raise ValueError(f"{params_file} has no '{NODE_NAME}:' or '/**:' section")
    return out


def _setup(context: LaunchContext) -> list[Any]:
    """The node and its transitions, from the evaluated launch arguments."""

    def arg(name: str) -> str:
        return LaunchConfiguration(name).perform(context)

    parameters = node_parameters(arg("params_file"))
    parameters["use_sim_time"] = _flag("use_sim_time", arg("use_sim_time"))
    parameters["autostart"] = False
    node = LifecycleNode(
        package=PACKAGE,
        executable=EXECUTABLE,
        name=NODE_NAME,
        namespace=arg("namespace"),
        output="screen",
        parameters=[parameters],
        remappings=parse_remappings(arg("remappings")),
    )
    actions: list[Any] = [node]
    if _flag("autostart", arg("autostart")):
        actions += [
            RegisterEventHandler(
                OnStateTransition(
                    target_lifecycle_node=node,
                    start_state="configuring",
                    goal_state="inactive",
                    entities=[
                        EmitEvent(
                            event=ChangeState(
                                lifecycle_node_matcher=matches_action(node),
                                transition_id=Transition.TRANSITION_ACTIVATE,
                            )
                        )
                    ],
                )
            ),
            EmitEvent(
                event=ChangeState(
                    lifecycle_node_matcher=matches_action(node),
                    transition_id=Transition.TRANSITION_CONFIGURE,
                )
            ),
        ]
    return actions


def generate_launch_description() -> LaunchDescription:
    """Launch arguments, then the node (built once they are known)."""
    default_params = PathJoinSubstitution([FindPackageShare(PACKAGE), "config", "posegraph.yaml"])
    return LaunchDescription(
        [
            DeclareLaunchArgument(
                "params_file", default_value=default_params, description="ROS 2 parameter file"
            ),
            DeclareLaunchArgument(
                "use_sim_time", default_value="false", description="follow /clock"
            ),
            DeclareLaunchArgument(
                "namespace", default_value="", description="namespace of the node"
            ),
            DeclareLaunchArgument(
                "remappings",
                default_value="",
                description="topic remappings, e.g. 'odom:=/wheel/odom loop_closures:=/lc'",
            ),
            DeclareLaunchArgument(
                "autostart",
                default_value="true",
                description="configure and activate the node (false: leave it to a manager)",
            ),
            OpaqueFunction(function=_setup),
        ]
    )
