"""Message construction for two flavours: rclpy classes and rosbags typestore dataclasses.

A *flavour* selects the message classes. ``"rclpy"`` uses the generated Python classes of the
ROS 2 wheels (``sensor_msgs.msg.PointCloud2`` ...), imported lazily so that the rosbags flavour
works without ROS. A rosbags ``Typestore`` (or the string ``"rosbags"`` for
``get_typestore(Stores.ROS2_JAZZY)``) uses the typestore's dataclasses, which are what
``rosbags`` serialises into bags. Every builder of ``msg_tools`` goes through :func:`make_message`,
so one implementation serves both.
"""

from __future__ import annotations

import functools
import importlib
from typing import Any, Literal, Union

import numpy as np
from rosbags.interfaces import Nodetype, Typestore
from rosbags.typesys import Stores, get_typestore

from msg_tools.errors import InputError

Flavour = Union[Literal["rclpy", "rosbags"], Typestore]

NANOSECONDS_PER_SECOND = 1_000_000_000

_NUMPY_OF_ROS_BASE = {
    "bool": np.bool_,
    "byte": np.uint8,
    "char": np.uint8,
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


class MessageError(InputError):
    """Invalid input to a message builder (wrong shape, non-finite value, unknown flavour)."""


@functools.cache
def jazzy_typestore() -> Typestore:
    """The rosbags typestore of ROS 2 Jazzy, shared by all of msg_tools."""
    return get_typestore(Stores.ROS2_JAZZY)


def resolve_flavour(flavour: Flavour) -> Literal["rclpy"] | Typestore:
    """``"rclpy"`` or a Typestore; ``"rosbags"`` becomes the Jazzy typestore."""
    if flavour == "rosbags":
        return jazzy_typestore()
    if flavour == "rclpy" or hasattr(flavour, "fielddefs"):
        return flavour
    raise MessageError(f"unknown message flavour {flavour!r}: use 'rclpy', 'rosbags' or a rosbags Typestore")


def is_rclpy(flavour: Flavour) -> bool:
    """True when ``flavour`` selects the rclpy message classes."""
    return resolve_flavour(flavour) == "rclpy"


def rclpy_message_class(msgtype: str) -> type:
    """The rclpy class of ``msgtype`` ("pkg/msg/Name"); ImportError when the package is absent."""
    package, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.msg"), name)


def _default_of_base(ros_type: str) -> Any:
    if ros_type == "string":
        return ""
    if ros_type == "bool":
        return False
    return _NUMPY_OF_ROS_BASE[ros_type](0).item()


def _default_field(typestore: Typestore, desc: tuple) -> Any:
    node, detail = desc
    if node == Nodetype.BASE:
        return _default_of_base(detail[0])
    if node == Nodetype.NAME:
        return _default_rosbags_message(typestore, detail)
    element, length = detail
    if node == Nodetype.SEQUENCE:
        length = 0
    if element[0] == Nodetype.BASE and element[1][0] != "string":
        return np.zeros(length, dtype=_NUMPY_OF_ROS_BASE[element[1][0]])
    return [_default_field(typestore, element) for _ in range(length)]


def _default_rosbags_message(typestore: Typestore, msgtype: str, **given: Any) -> Any:
    _, fields = typestore.fielddefs[msgtype]
    values = {name: given.pop(name) if name in given else _default_field(typestore, desc) for name, desc in fields}
    if given:
        raise MessageError(f"{msgtype} has no field(s) {sorted(given)}")
    return typestore.types[msgtype](**values)


def make_message(flavour: Flavour, msgtype: str, **fields: Any) -> Any:
    """A message of type ``msgtype`` ("pkg/msg/Name") in ``flavour``; unset fields take ROS defaults.

    Nested messages passed in ``fields`` must be of the same flavour.
    """
    resolved = resolve_flavour(flavour)
    if resolved == "rclpy":
        return rclpy_message_class(msgtype)(**fields)
    return _default_rosbags_message(resolved, msgtype, **fields)


def make_time(stamp_ns: int, flavour: Flavour = "rclpy") -> Any:
    """builtin_interfaces/Time of an integer stamp in nanoseconds (non-negative)."""
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        raise MessageError(f"stamp_ns must be non-negative, got {stamp_ns}")
    sec, nanosec = divmod(stamp_ns, NANOSECONDS_PER_SECOND)
    return make_message(flavour, "builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec)


def make_header(stamp_ns: int, frame_id: str, flavour: Flavour = "rclpy") -> Any:
    """std_msgs/Header with the stamp in nanoseconds and the frame id."""
    return make_message(flavour, "std_msgs/msg/Header", stamp=make_time(stamp_ns, flavour), frame_id=str(frame_id))


def make_duration(seconds: float, flavour: Flavour = "rclpy") -> Any:
    """builtin_interfaces/Duration of ``seconds`` (non-negative, finite)."""
    if not np.isfinite(seconds) or seconds < 0:
        raise MessageError(f"duration must be finite and non-negative, got {seconds}")
    sec, nanosec = divmod(round(seconds * NANOSECONDS_PER_SECOND), NANOSECONDS_PER_SECOND)
    return make_message(flavour, "builtin_interfaces/msg/Duration", sec=sec, nanosec=nanosec)


def stamp_ns_of(header_or_time: Any) -> int:
    """Integer nanoseconds of a std_msgs/Header or builtin_interfaces/Time (either flavour)."""
    time = getattr(header_or_time, "stamp", header_or_time)
    try:
        return int(time.sec) * NANOSECONDS_PER_SECOND + int(time.nanosec)
    except AttributeError as err:
        raise MessageError(f"{type(header_or_time).__name__} is neither a Header nor a Time") from err
