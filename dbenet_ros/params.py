"""ROS 2 parameters of ``dbenet_register`` <-> :class:`dbenet_core.config.RegistrationConfig`.

Registration parameters take their defaults from a preset of :mod:`dbenet_core.config`
(parameter ``preset``, declared first), never from numbers written here. Distances are exposed in
metres; where the configuration stores a multiple of the voxel size (RANSAC distance, maximum
inlier RMSE) the default follows the effective ``voxel_size`` (declared second), so overriding the
voxel size alone keeps the preset's proportions. Node parameters (mode, frames, QoS, publishing)
have their defaults in :data:`NODE_PARAMETERS`.

Parameters are read at start-up (read-only afterwards); a value outside its range or choices
stops the node with a :class:`ParameterError` naming the parameter.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from dbenet_core import config as core_config
from dbenet_core.config import RegistrationConfig
from dbenet_core.errors import InputError


class ParameterError(InputError):
    """A parameter value outside its choices or range; the message names the parameter."""


@dataclass(frozen=True)
class ParameterSpec:
    """One declared parameter: description, and a numeric range or a set of string choices."""

    name: str
    description: str
    range: tuple[float, float] | None = None
    choices: tuple[str, ...] = ()


@dataclass(frozen=True)
class ConfigParameter(ParameterSpec):
    """A parameter stored in ``RegistrationConfig.<section>.<key>``.

    ``to_field(value, voxel_size)`` converts the parameter value to the stored field and
    ``from_field(field, voxel_size)`` back (identity unless the two differ in units).
    """

    section: str = ""
    key: str = ""
    to_field: Callable[[Any, float], Any] = lambda value, voxel_size: value
    from_field: Callable[[Any, float], Any] = lambda field, voxel_size: field


@dataclass(frozen=True)
class NodeParameter(ParameterSpec):
    """A parameter of the node itself (not of the registration pipeline), with its default."""

    default: Any = None


def _metres_to_factor(metres: float, voxel_size: float) -> float:
    return float(metres) / voxel_size


def _factor_to_metres(factor: float, voxel_size: float) -> float:
    return float(factor) * voxel_size


def _count_or_none(value: int, voxel_size: float) -> int | None:
    return int(value) if value > 0 else None


def _none_to_zero(field: int | None, voxel_size: float) -> int:
    return 0 if field is None else int(field)


def _device_choice(value: str) -> str:
    return "cuda" if value.startswith("cuda") else value


INF = math.inf

CONFIG_PARAMETERS: tuple[ConfigParameter, ...] = (
    ConfigParameter("voxel_size", "Voxel size in metres (descriptor scale, subsampling)", (1e-4, 100.0),
                    section="voxel", key="voxel_size"),
    ConfigParameter("model", "Descriptor model: a shipped name (indoor, outdoor) or a checkpoint path (dbenet only)",
                    section="descriptor", key="model"),
    ConfigParameter("descriptor", "Descriptor: dbenet (learned) or fpfh (hand-crafted)", choices=("dbenet", "fpfh"),
                    section="descriptor", key="name"),
    ConfigParameter("device", "Torch device of the descriptor network: cpu or cuda[:N]", choices=("cpu", "cuda"),
                    section="descriptor", key="device"),
    ConfigParameter("threads", "Torch threads of the network, the feature matching and RANSAC (0: leave torch's setting, one per core by default)",
                    (0, 1024), section="descriptor", key="threads", to_field=_count_or_none, from_field=_none_to_zero),
    ConfigParameter("min_range", "Points closer than this to the sensor are dropped (metres)", (0.0, 1e4),
                    section="voxel", key="min_range"),
    ConfigParameter("max_range", "Points farther than this from the sensor are dropped (metres, .inf: none)",
                    (0.0, INF), section="voxel", key="max_range"),
    ConfigParameter("max_points", "Random subsample to at most this many points after range cropping (0: all)",
                    (0, 100_000_000), section="voxel", key="max_points",
                    to_field=_count_or_none, from_field=_none_to_zero),
    ConfigParameter("num_keypoints", "Keypoints sampled per cloud before feature matching (0: all)",
                    (0, 100_000_000), section="match", key="num_keypoints",
                    to_field=_count_or_none, from_field=_none_to_zero),
    ConfigParameter("mutual_filter", "Keep only mutual nearest-neighbour feature matches", section="match",
                    key="mutual"),
    ConfigParameter("ransac_max_iterations", "RANSAC iteration cap", (1, 100_000_000), section="ransac",
                    key="max_iterations"),
    ConfigParameter("ransac_confidence", "RANSAC confidence for early termination", (0.0, 1.0), section="ransac",
                    key="confidence"),
    ConfigParameter("ransac_distance", "RANSAC inlier distance (metres)", (1e-4, 100.0), section="ransac",
                    key="distance_factor", to_field=_metres_to_factor, from_field=_factor_to_metres),
    ConfigParameter("ransac_time_budget", "Wall-time budget of RANSAC (seconds)", (0.001, 600.0), section="ransac",
                    key="time_budget_s"),
    ConfigParameter("refine", "Refinement after RANSAC: none or point_to_plane (ICP)",
                    choices=("none", "point_to_plane"), section="refine", key="method"),
    ConfigParameter("min_inliers", "Gate: minimum RANSAC inlier count", (0, 100_000_000), section="gates",
                    key="min_inliers"),
    ConfigParameter("min_fitness", "Gate: minimum fitness (inliers / source points)", (0.0, 1.0), section="gates",
                    key="min_fitness"),
    ConfigParameter("max_inlier_rmse", "Gate: maximum inlier RMSE (metres)", (1e-4, 100.0), section="gates",
                    key="max_inlier_rmse_factor", to_field=_metres_to_factor, from_field=_factor_to_metres),
    ConfigParameter("max_translation", "Gate: largest jump in translation from the prior motion (metres, .inf: none)",
                    (0.0, INF), section="gates", key="max_translation"),
    ConfigParameter("max_rotation_deg", "Gate: largest jump in rotation from the prior motion (degrees, .inf: none)",
                    (0.0, INF), section="gates", key="max_rotation_deg"),
)

NODE_PARAMETERS: tuple[NodeParameter, ...] = (
    NodeParameter("mode", "sequential: odometry from 'points'; pair: register 'source_points' to 'target_points'",
                  choices=("sequential", "pair"), default="sequential"),
    NodeParameter("max_consecutive_rejections", "Rejections in a row before ERROR and re-initialisation",
                  (1, 100_000), default=5),
    NodeParameter("max_input_points", "Messages with more points than this are refused (guards memory and latency)",
                  (1, 100_000_000), default=1_000_000),
    NodeParameter("odom_frame", "Frame of the odometry", default="odom"),
    NodeParameter("base_frame", "Child frame of the odometry: the frame of the input clouds (sensor frame); "
                  "empty: the cloud's frame_id. No base->sensor extrinsic is applied", default=""),
    NodeParameter("publish_tf", "Publish odom_frame -> base_frame on /tf (needs tf2_msgs)", default=True),
    NodeParameter("publish_markers", "Publish the correspondences as a MarkerArray", default=True),
    NodeParameter("publish_aligned", "Publish the source cloud transformed into the target frame", default=False),
    NodeParameter("max_markers", "Most correspondence lines per MarkerArray", (0, 100_000), default=500),
    NodeParameter("pair_slop", "Pair mode: largest stamp difference of a source/target pair (seconds)",
                  (0.0, 3600.0), default=0.05),
    NodeParameter("qos_reliability", "Input QoS: reliable, best_effort, or auto (follow the publishers)",
                  choices=("reliable", "best_effort", "auto"), default="reliable"),
    NodeParameter("qos_depth", "Input QoS history depth (keep last)", (1, 5), default=2),
)

PRESET_PARAMETER = ParameterSpec("preset", "Registration preset giving every default", choices=tuple(core_config.PRESETS))
DEFAULT_PRESET = "outdoor"


@dataclass(frozen=True)
class NodeSettings:
    """Values of :data:`NODE_PARAMETERS` (and the preset name) after declaration."""

    preset: str
    mode: str
    max_consecutive_rejections: int
    max_input_points: int
    odom_frame: str
    base_frame: str
    publish_tf: bool
    publish_markers: bool
    publish_aligned: bool
    max_markers: int
    pair_slop: float
    qos_reliability: str
    qos_depth: int


def config_parameter_values(config: RegistrationConfig) -> dict[str, Any]:
    """The registration parameters (name -> value, metres) that describe ``config``."""
    voxel_size = config.voxel_size
    return {
        spec.name: spec.from_field(getattr(getattr(config, spec.section), spec.key), voxel_size)
        for spec in CONFIG_PARAMETERS
    }


def preset_parameter_values(preset: str, voxel_size: float | None = None) -> dict[str, Any]:
    """Default registration parameters of a preset, at ``voxel_size`` when given (metres)."""
    config = core_config.preset(preset)
    if voxel_size is not None:
        config = core_config.with_voxel_size(config, voxel_size)
    return config_parameter_values(config)


def _type_name(value: Any) -> str:
    """"boolean", "integer", "number" or "string": the kind of parameter value ``value`` is."""
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    return "number" if isinstance(value, float) else "string"


def _accepts(expected: str, value: Any) -> bool:
    if expected == "number":
        return _type_name(value) in ("integer", "number")
    return _type_name(value) == expected and (expected != "string" or isinstance(value, str))


def check_value(spec: ParameterSpec, value: Any, default: Any = None) -> Any:
    """``value`` when it has the parameter's type and is within ``spec``'s range / choices, else
    :class:`ParameterError`.

    The type is the type of ``default`` when given (an integer default takes integers only, a
    number default integers or floats); choices take strings and ranges numbers in any case.
    """
    expected = _type_name(default) if default is not None else "string" if spec.choices else None
    if spec.range is not None and expected in (None, "string"):
        expected = "number"
    if expected is not None and not _accepts(expected, value):
        raise ParameterError(f"parameter {spec.name!r} is {value!r} ({type(value).__name__}); expected type {expected}")
    if spec.choices:
        choice = _device_choice(value) if spec.name == "device" else value
        if choice not in spec.choices:
            raise ParameterError(f"parameter {spec.name!r} is {value!r}; expected one of {list(spec.choices)}")
    if spec.range is not None:
        low, high = spec.range
        if isinstance(value, bool) or not low <= value <= high:
            raise ParameterError(f"parameter {spec.name!r} is {value!r}; expected a number in [{low}, {high}]")
    return value


def registration_config(preset: str, values: Mapping[str, Any]) -> RegistrationConfig:
    """The preset's configuration with the registration parameters in ``values`` applied.

    ``values`` maps names of :data:`CONFIG_PARAMETERS` to parameter values (metres); missing
    names keep the preset's value. Unknown names or values out of range raise ParameterError.
    """
    check_value(PRESET_PARAMETER, preset)
    specs = {spec.name: spec for spec in CONFIG_PARAMETERS}
    unknown = set(values) - set(specs)
    if unknown:
        raise ParameterError(f"unknown registration parameter(s) {sorted(unknown)}; expected some of {sorted(specs)}")
    config = core_config.preset(preset)
    if "voxel_size" in values:
        config = core_config.with_voxel_size(config, check_value(specs["voxel_size"], values["voxel_size"]))
    defaults = config_parameter_values(config)
    sections = {name: getattr(config, name) for name in {spec.section for spec in CONFIG_PARAMETERS}}
    for name, value in values.items():
        spec = specs[name]
        if name == "voxel_size":
            continue
        field = spec.to_field(check_value(spec, value, defaults[name]), config.voxel_size)
        sections[spec.section] = dataclasses.replace(sections[spec.section], **{spec.key: field})
    return config.replace(**sections)


def check_node_values(values: Mapping[str, Any]) -> dict[str, Any]:
    """``values`` (names of :data:`NODE_PARAMETERS` -> values) after :func:`check_value` against each
    parameter's type and range; unknown names raise ParameterError."""
    specs = {spec.name: spec for spec in NODE_PARAMETERS}
    if unknown := set(values) - set(specs):
        raise ParameterError(f"unknown node parameter(s) {sorted(unknown)}; expected some of {sorted(specs)}")
    return {name: check_value(specs[name], value, specs[name].default) for name, value in values.items()}


def declare_parameters(node: Any) -> tuple[NodeSettings, RegistrationConfig]:
    """Declare every parameter on an rclpy ``node`` and return the node settings and the configuration.

    Declaration order matters: ``preset`` first, then ``voxel_size``, so that the defaults of the
    remaining registration parameters come from that preset at that voxel size.
    """
    preset = check_value(PRESET_PARAMETER, _declare(node, PRESET_PARAMETER, DEFAULT_PRESET))
    voxel_spec = CONFIG_PARAMETERS[0]
    voxel_size = check_value(voxel_spec, _declare(node, voxel_spec, preset_parameter_values(preset)["voxel_size"]))
    defaults = preset_parameter_values(preset, voxel_size)
    values = {spec.name: check_value(spec, _declare(node, spec, defaults[spec.name]), defaults[spec.name])
              for spec in CONFIG_PARAMETERS[1:]}
    values["voxel_size"] = voxel_size
    settings = check_node_values({spec.name: _declare(node, spec, spec.default) for spec in NODE_PARAMETERS})
    return NodeSettings(preset=preset, **settings), registration_config(preset, values)


def _declare(node: Any, spec: ParameterSpec, default: Any) -> Any:
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    descriptor = ParameterDescriptor(description=spec.description, read_only=True)
    if spec.choices:
        descriptor.additional_constraints = "one of: " + ", ".join(spec.choices)
    if spec.range is not None and isinstance(default, int) and not isinstance(default, bool):
        descriptor.integer_range = [IntegerRange(from_value=int(spec.range[0]), to_value=int(spec.range[1]), step=0)]
    elif spec.range is not None:
        default = float(default)
        descriptor.floating_point_range = [
            FloatingPointRange(from_value=float(spec.range[0]), to_value=float(spec.range[1]), step=0.0)
        ]
    return node.declare_parameter(spec.name, default, descriptor).value
