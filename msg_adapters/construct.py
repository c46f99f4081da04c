"""Build messages of rclpy or rosbags classes through one interface.

rclpy message classes take keyword arguments and default every omitted field;
rosbags classes are plain dataclasses that require every field. ``make`` hides
the difference, and ``field_class`` finds the class of a nested field from the
outer class alone, so builders need only the top-level class.

rosbags shares one class between distributions whose definition did not
change (Jazzy's ``MarkerArray`` is Dashing's class) while the nested types
differ, so nested rosbags types are resolved by name in one typestore:
ROS 2 Jazzy's (with ``posegraph_msgs`` registered) unless
``set_rosbags_typestore`` chose another.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from functools import cache
from typing import Any

import numpy as np

# rosbags field-definition node types (rosbags.typesys.base.Nodetype values).
_BASE, _NAME, _ARRAY, _SEQUENCE = 1, 2, 3, 4
# Numpy dtypes of ROS basic types, as rosbags stores numeric arrays.
_NUMPY_DTYPES = {
    "bool": np.bool_,
    "byte": np.uint8,
    "char": np.uint8,
    "octet": np.uint8,
    "int8": np.int8,
    "uint8": np.uint8,
    "int16": np.int16,
    "uint16": np.uint16,
    "int32": np.int32,
    "uint32": np.uint32,
    "int64": np.int64,
    "uint64": np.uint64,
    "float32": np.float32,
    "float64": np.float64,
}

_typestore: Any = None


def set_rosbags_typestore(typestore: Any) -> None:
    """Resolve nested rosbags types in ``typestore`` (default: ROS 2 Jazzy's)."""
    global _typestore
    _typestore = typestore
    _rosbags_fields.cache_clear()
    field_class.cache_clear()


def _store() -> Any:
    """The typestore for rosbags classes, created on first use."""
    global _typestore
    if _typestore is None:
        from rosbags.typesys import Stores, get_typestore

        from msg_adapters.definitions import register_posegraph_types

        _typestore = get_typestore(Stores.ROS2_JAZZY)
        # This project's own messages, so their rosbags classes resolve too.
        register_posegraph_types(_typestore)
    return _typestore


def is_rclpy_class(msg_cls: type) -> bool:
    """True for rosidl-generated (rclpy) message classes."""
    return hasattr(msg_cls, "get_fields_and_field_types")


@cache
def _rosbags_fields(msgtype: str) -> dict[str, tuple]:
    """Field name -> rosbags field definition ``(nodetype, details)``."""
    _, fields = _store().fielddefs[msgtype]
    return dict(fields)


@cache
def field_class(msg_cls: type, field: str) -> type:
    """Class of a nested message field, or of the elements of a message sequence.

    Args:
        msg_cls: rclpy or rosbags message class.
        field: field name, e.g. ``"header"`` or ``"poses"``.

    Returns:
        The message class of that field (element class for sequences/arrays).

    Raises:
        KeyError: the field does not exist or is not of a message type.
    """
    if is_rclpy_class(msg_cls):
        index = list(msg_cls.get_fields_and_field_types()).index(field)
        slot = msg_cls.SLOT_TYPES[index]
        slot = getattr(slot, "value_type", slot)  # sequences and arrays
        if not hasattr(slot, "namespaces"):
            raise KeyError(f"{msg_cls.__name__}.{field} is not a message field")
        return getattr(importlib.import_module(".".join(slot.namespaces)), slot.name)
    nodetype, details = _rosbags_fields(msg_cls.__msgtype__)[field]
    if nodetype in (_ARRAY, _SEQUENCE):
        nodetype, details = details[0]
    if nodetype != _NAME:
        raise KeyError(f"{msg_cls.__msgtype__}.{field} is not a message field")
    return _store().types[details]


def _basic_default(type_name: str) -> Callable[[], Any]:
    """Zero value factory of a ROS basic type."""
    if type_name in ("string", "wstring"):
        return str
    if type_name == "bool":
        return bool
    if type_name.startswith("float"):
        return float
    return int


def _default_factory(definition: tuple) -> Callable[[], Any]:
    """Zero value factory of one rosbags field definition."""
    nodetype, details = definition
    if nodetype == _BASE:
        return _basic_default(details[0])
    if nodetype == _NAME:
        nested = _store().types[details]
        return lambda: make(nested)
    (inner_type, inner), length = details
    length = length if nodetype == _ARRAY else 0
    if inner_type == _BASE and inner[0] in _NUMPY_DTYPES:
        dtype = _NUMPY_DTYPES[inner[0]]
        return lambda: np.zeros(length, dtype=dtype)
    element = _default_factory((inner_type, inner))
    return lambda: [element() for _ in range(length)]


@cache
def _rosbags_default_factories(msg_cls: type) -> dict[str, Callable[[], Any]]:
    """Per-field zero-value factories of a rosbags class."""
    fields = _rosbags_fields(msg_cls.__msgtype__)
    return {name: _default_factory(definition) for name, definition in fields.items()}


def make(msg_cls: type, **fields: Any) -> Any:
    """Instantiate a message class, zero-filling omitted fields.

    Args:
        msg_cls: rclpy or rosbags message class.
        **fields: field values (nested messages already built).

    Returns:
        A message instance.
    """
    if is_rclpy_class(msg_cls):
        return msg_cls(**fields)
    for name, factory in _rosbags_default_factories(msg_cls).items():
        if name not in fields:
            fields[name] = factory()
    return msg_cls(**fields)
