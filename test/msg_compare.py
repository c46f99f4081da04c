"""Compare ROS messages by their decoded values, never by their CDR bytes.

Serialized bytes are not data. rclpy's ``serialize_message`` leaves the CDR
alignment padding uninitialised (the padding after ``child_frame_id`` of an
Odometry differs from one serialisation to the next, with the heap layout), and
floats computed on another processor (other numpy SIMD kernels, another
OpenBLAS kernel) differ in their last bits. So tests decode both sides and
compare the fields: integers, strings and booleans exactly, floats within a
tolerance the caller states (zero: bit-identical values).

Works on rosbags messages (dataclasses, what ``bags.deserialize`` gives) and on
rclpy messages (``get_fields_and_field_types``), also one against the other.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def message_leaves(msg: Any, prefix: str = "") -> dict[str, Any]:
    """``{field path: value}`` of every leaf of ``msg``; float sequences as float arrays."""
    if hasattr(msg, "get_fields_and_field_types"):  # rclpy
        names = list(msg.get_fields_and_field_types())
    elif hasattr(msg, "__dataclass_fields__"):  # rosbags
        names = [n for n in msg.__dataclass_fields__ if n != "__msgtype__"]
    else:
        return {prefix: _leaf(msg)}
    out: dict[str, Any] = {}
    for name in names:
        value = getattr(msg, name)
        path = f"{prefix}.{name}" if prefix else name
        if isinstance(value, (list, tuple)) and value and _is_message(value[0]):
            out[f"{path}#len"] = len(value)
            for k, item in enumerate(value):
                out.update(message_leaves(item, f"{path}[{k}]"))
        else:
            out.update(message_leaves(value, path))
    return out


def _is_message(value: Any) -> bool:
    return hasattr(value, "get_fields_and_field_types") or hasattr(value, "__dataclass_fields__")


def _leaf(value: Any) -> Any:
    """Sequences of numbers as numpy arrays (rclpy gives array.array, lists or ndarrays)."""
    if isinstance(value, (str, bytes)):
        return value
    try:
        array = np.asarray(value)
    except (TypeError, ValueError):
        return value
    if array.dtype.kind in "fiub" and array.ndim >= 1:
        return array.astype(np.float64) if array.dtype.kind == "f" else array
    return value


def assert_messages_match(
    got: Any, expected: Any, *, abs_tol: float = 0.0, array_rel_tol: float = 0.0, where: str = ""
) -> None:
    """Every field of ``got`` equals that of ``expected``, floats within the tolerances.

    Args:
        got: decoded message.
        expected: decoded message of the same type.
        abs_tol: largest difference of a float scalar field.
        array_rel_tol: largest difference of an element of a float array field (a
            covariance), relative to the largest magnitude in the expected array.
        where: text naming the message in the failure.
    """
    a, b = message_leaves(got), message_leaves(expected)
    assert a.keys() == b.keys(), f"{where}: fields differ: {sorted(a.keys() ^ b.keys())}"
    for path, want in b.items():
        have = a[path]
        label = f"{where} {path}"
        if isinstance(want, np.ndarray):
            have = np.asarray(have)
            assert have.shape == want.shape, f"{label}: shape {have.shape} != {want.shape}"
            if want.dtype.kind == "f":
                bound = array_rel_tol * (float(np.abs(want).max()) if want.size else 0.0)
                worst = float(np.abs(have - want).max()) if want.size else 0.0
                assert worst <= bound, f"{label}: differs by {worst:.3g} > {bound:.3g}"
            else:
                assert np.array_equal(have, want), f"{label}: {have} != {want}"
        elif isinstance(want, float):
            assert abs(have - want) <= abs_tol, f"{label}: {have!r} != {want!r} (tol {abs_tol})"
        else:
            assert have == want, f"{label}: {have!r} != {want!r}"
