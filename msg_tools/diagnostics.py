"""diagnostic_msgs/DiagnosticArray with one status, for either flavour."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from msg_tools.messages import Flavour, MessageError, is_rclpy, make_header, make_message

LEVELS = {"OK": 0, "WARN": 1, "ERROR": 2, "STALE": 3}


def level_number(level: str | int) -> int:
    """Numeric DiagnosticStatus level of "OK" | "WARN" | "ERROR" | "STALE" or of 0..3."""
    number = LEVELS.get(level.upper()) if isinstance(level, str) else level
    if number not in LEVELS.values() or isinstance(number, bool):
        raise MessageError(f"diagnostic level must be one of {list(LEVELS)} or 0..3, got {level!r}")
    return int(number)


def format_value(value: object) -> str:
    """The KeyValue text of a value: floats with 6 significant digits, booleans lower case."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def diagnostic_array(
    name: str,
    level: str | int,
    message: str,
    values: Mapping[str, object],
    *,
    stamp_ns: int,
    hardware_id: str = "",
    flavour: Flavour = "rclpy",
) -> Any:
    """DiagnosticArray holding one DiagnosticStatus ``name`` with ``values`` as key/value strings."""
    number = level_number(level)
    status = make_message(
        flavour,
        "diagnostic_msgs/msg/DiagnosticStatus",
        level=bytes([number]) if is_rclpy(flavour) else number,
        name=str(name),
        message=str(message),
        hardware_id=str(hardware_id),
        values=[
            make_message(flavour, "diagnostic_msgs/msg/KeyValue", key=str(key), value=format_value(value))
            for key, value in values.items()
        ],
    )
    return make_message(
        flavour,
        "diagnostic_msgs/msg/DiagnosticArray",
        header=make_header(stamp_ns, "", flavour),
        status=[status],
    )
