"""ROS parameters of the node, declared once from ``Config.parameter_specs()``.

Ranges go into the descriptors (so ``ros2 param describe`` shows them and rcl
checks numbers), choices into ``additional_constraints``; every change, at
start-up or later, is also validated by building a ``Config``, so one code path
decides what is valid and its message names the parameter.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.exceptions import ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter

from posegraph_ros.backend.config import Config, ConfigError, ParamSpec

CONFIG_NAMES = frozenset(spec.name for spec in Config.parameter_specs())


def descriptor_for(spec: ParamSpec) -> ParameterDescriptor:
    """ParameterDescriptor with description, range or choices and read-only flag."""
    descriptor = ParameterDescriptor(description=spec.description, read_only=spec.read_only)
    if spec.choices:
        descriptor.additional_constraints = "one of: " + ", ".join(spec.choices)
    has_range = spec.min is not None and spec.max is not None
    if has_range and isinstance(spec.default, float):
        descriptor.floating_point_range = [
            FloatingPointRange(from_value=float(spec.min), to_value=float(spec.max), step=0.0)
        ]
    elif has_range and isinstance(spec.default, int) and not isinstance(spec.default, bool):
        descriptor.integer_range = [
            IntegerRange(from_value=int(spec.min), to_value=int(spec.max), step=1)
        ]
    return descriptor


def _declared_value(spec: ParamSpec) -> Any:
    """The value (or, for an empty array, the type) a parameter is declared with.

    rclpy types a parameter from its default; an empty list would become a byte
    array, so an array parameter with an empty default is declared by type
    only (left unset until a file or the command line sets it).
    """
    if spec.item_type is None:
        return spec.default
    if spec.default:
        return list(spec.default)
    return Parameter.Type.DOUBLE_ARRAY if spec.item_type is float else Parameter.Type.STRING_ARRAY


def declare_config_parameters(node: Node) -> None:
    """Declare every Config field as a parameter (overrides from the command line apply)."""
    node.declare_parameters(
        "",
        [
            (spec.name, _declared_value(spec), descriptor_for(spec))
            for spec in Config.parameter_specs()
        ],
    )


def config_from_node(node: Node) -> Config:
    """Validated Config of the node's current parameter values.

    Raises:
        ConfigError: a value is invalid (the message names it).
    """
    values = {}
    for name in CONFIG_NAMES:
        try:
            values[name] = node.get_parameter(name).value
        except ParameterUninitializedException:  # an unset array: the Config default
            continue
    return Config.from_dict(values)


def check_parameter_changes(current: dict[str, Any], params: Iterable[Parameter]) -> str:
    """Why a batch of parameter changes is invalid, or ``""`` when it is fine.

    Args:
        current: ``{name: value}`` the changes apply to (undeclared names keep
            their defaults).
        params: the parameters being set.
    """
    # None: an array declared by type only (no value yet) keeps its Config default.
    changes = {p.name: p.value for p in params if p.name in CONFIG_NAMES and p.value is not None}
    if not changes:
        return ""
    try:
        Config.from_dict({**current, **changes})
    except ConfigError as exc:
        return str(exc)
    return ""


def set_parameters_result(reason: str) -> SetParametersResult:
    """SetParametersResult refusing with ``reason``, or accepting when it is empty."""
    return SetParametersResult(successful=not reason, reason=reason)
