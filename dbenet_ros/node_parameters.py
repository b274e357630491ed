"""Declaring the parameters of :mod:`dbenet_ros.params` on an rclpy node: each with its
description, read-only, with its range, choices or list length, its default from the dataclasses."""

from __future__ import annotations

from typing import Any

from dbenet_ros.params import (DEFAULT_PRESET, PARAMETERS, PRESET_PARAMETER, NodeParameters, ParameterSpec, check_value,
                               node_parameters, parameter_defaults)


def declare_parameters(node: Any) -> NodeParameters:
    """Declare every parameter on an rclpy ``node`` (with its description, range or choices) and
    return their values.

    ``preset`` is declared first and ``voxel_size`` second, so that the defaults of the other
    parameters come from that preset at that voxel size.
    """
    preset = check_value(PRESET_PARAMETER, _declare(node, PRESET_PARAMETER, DEFAULT_PRESET))
    voxel_spec = PARAMETERS["voxel_size"]
    voxel_default = parameter_defaults(preset)["voxel_size"]
    voxel_size = check_value(voxel_spec, _declare(node, voxel_spec, voxel_default), voxel_default)
    defaults = parameter_defaults(preset, voxel_size)
    values = {name: _declare(node, spec, defaults[name]) for name, spec in PARAMETERS.items() if name != "voxel_size"}
    return node_parameters(preset, {**values, "voxel_size": voxel_size})


def _declare(node: Any, spec: ParameterSpec, default: Any) -> Any:
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    descriptor = ParameterDescriptor(description=spec.description, read_only=True)
    if spec.choices:
        descriptor.additional_constraints = "one of: " + ", ".join(spec.choices)
    if spec.length is not None:
        descriptor.additional_constraints = f"{spec.length} numbers"
    if spec.range is not None and isinstance(default, int) and not isinstance(default, bool):
        descriptor.integer_range = [IntegerRange(from_value=int(spec.range[0]), to_value=int(spec.range[1]), step=0)]
    elif spec.range is not None:
        default = float(default)
        descriptor.floating_point_range = [
            FloatingPointRange(from_value=float(spec.range[0]), to_value=float(spec.range[1]), step=0.0)
        ]
    value = node.declare_parameter(spec.name, default, descriptor).value
    return list(value) if spec.length is not None else value
