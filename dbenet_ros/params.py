"""ROS 2 parameters of ``dbenet_register`` <-> the configuration dataclasses.

Every parameter sets one field of a dataclass and takes its default from that dataclass, never
from a number written here:

- registration parameters: the sections of :class:`dbenet_core.config.RegistrationConfig` of the
  preset named by parameter ``preset``;
- ``odometry``: :class:`dbenet_core.config.OdometryConfig`;
- ``outputs`` (frames, extrinsic, optional outputs): :class:`dbenet_ros.outputs.OutputOptions`;
- ``node`` (mode, input guard, pairing, QoS, the localize mode's map and odometry): :class:`NodeOptions` below;
- ``localize.<field>``: one per field of :class:`dbenet_core.localization.LocalizeConfig`, derived
  from the dataclass (its defaults; the dataclass checks the values).

:data:`PARAMETERS` says which field each parameter sets, with its description and range.
Distances are exposed in metres; where the configuration stores a multiple of the voxel size
(RANSAC distance, maximum inlier RMSE) the default follows the effective ``voxel_size``, so
overriding the voxel size alone keeps the preset's proportions.

Parameters are read at start-up (read-only afterwards); a value of the wrong type, outside its
range or choices stops the node with a :class:`ParameterError` naming the parameter.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, get_args

from dbenet_core import config as core_config
from dbenet_core import presets
from dbenet_core.checkpoints import CheckpointError
from dbenet_core.config import OdometryConfig, RegistrationConfig
from dbenet_core.errors import InputError
from dbenet_core.localization.localize_config import LocalizeConfig
from dbenet_ros.outputs import OutputOptions


class ParameterError(InputError):
    """A parameter value of the wrong type, outside its choices or range; the message names the parameter."""


@dataclass(frozen=True)
class NodeOptions:
    """The node's own settings (not the registration's, the odometry's or the outputs').

    Localize mode: ``map_path`` is a map folder of ``dbenet map`` or its map.pcd; ``odom_topic`` a
    nav_msgs/Odometry topic of the odometry running beside the node (empty: none, odom is then the
    base's pose itself), whose message nearest a scan's stamp within ``odom_tolerance`` seconds
    gives map -> odom."""

    mode: str = "sequential"
    max_input_points: int = 1_000_000
    pair_slop: float = 0.05
    qos_reliability: str = "reliable"
    qos_depth: int = 2
    map_path: str = ""
    odom_topic: str = ""
    odom_tolerance: float = 0.05


@dataclass(frozen=True)
class NodeParameters:
    """Every parameter's value after declaration, as the dataclasses the code takes."""

    preset: str
    registration: RegistrationConfig
    odometry: OdometryConfig
    outputs: OutputOptions
    node: NodeOptions
    localize: LocalizeConfig = LocalizeConfig()


def _identity(value: Any, voxel_size: float) -> Any:
    return value


def _metres_to_factor(metres: float, voxel_size: float) -> float:
    return float(metres) / voxel_size


def _factor_to_metres(factor: float, voxel_size: float) -> float:
    return float(factor) * voxel_size


def _count_or_none(value: int, voxel_size: float) -> int | None:
    return int(value) if value > 0 else None


def _none_to_zero(field: int | None, voxel_size: float) -> int:
    return 0 if field is None else int(field)


def _weight_or_none(value: float, voxel_size: float) -> float | None:
    return float(value) if value >= 0 else None


def _none_to_negative(field: float | None, voxel_size: float) -> float:
    return -1.0 if field is None else float(field)


def _to_tuple(value: Any, voxel_size: float) -> tuple[float, ...]:
    return tuple(float(item) for item in value)


def _to_list(field: Any, voxel_size: float) -> list[float]:
    return [float(item) for item in field]


@dataclass(frozen=True)
class ParameterSpec:
    """One parameter: the field ``<section>.<key>`` it sets, a description, and a numeric range, a
    set of string choices or a list length.

    ``to_field(value, voxel_size)`` converts the parameter value to the stored field and
    ``from_field(field, voxel_size)`` back (identity unless the two differ in units or type).
    """

    name: str
    description: str
    section: str
    key: str
    range: tuple[float, float] | None = None
    choices: tuple[str, ...] = ()
    length: int | None = None
    to_field: Callable[[Any, float], Any] = _identity
    from_field: Callable[[Any, float], Any] = _identity


INF = math.inf
Spec = ParameterSpec
# LocalizeConfig fields that say how the code runs, not what it does: no parameter (the node runs the
# periodic check on a worker, replay in line and deterministic, as for the odometry's checks)
LOCALIZE_RUN_CHOICES = ("check_asynchronous",)


def _numeric_range(default: Any) -> tuple[float, float] | None:
    """The widest range of a dataclass field that checks its own values: counts, non-negative numbers."""
    if isinstance(default, bool) or not isinstance(default, (int, float)):
        return None
    return (0, 100_000_000) if isinstance(default, int) else (0.0, INF)

PARAMETERS: dict[str, ParameterSpec] = {spec.name: spec for spec in (
    # registration (RegistrationConfig sections)
    Spec("voxel_size", "Voxel size in metres (descriptor scale, subsampling)", "voxel", "voxel_size", (1e-4, 100.0)),
    Spec("model", "Descriptor model: a shipped name (indoor, outdoor) or a checkpoint path (dbenet only); "
         "the voxel size defaults to the one it was trained at", "descriptor", "model"),
    Spec("rescale", "Let the dbenet descriptor run at a voxel_size other than its model's (the cloud is scaled "
         "by model voxel / voxel_size); false refuses the mismatch", "descriptor", "rescale"),
    Spec("descriptor", "Descriptor: dbenet (learned) or fpfh (hand-crafted)", "descriptor", "name",
         choices=get_args(core_config.DescriptorName)),
    Spec("device", "Torch device of the descriptor network: cpu or cuda[:N]", "descriptor", "device",
         choices=("cpu", "cuda")),
    Spec("threads", "Torch threads of the network, the feature matching and RANSAC, set once at start-up "
         "(0: leave torch's setting, one per core by default)", "descriptor", "threads", (0, 1024),
         to_field=_count_or_none, from_field=_none_to_zero),
    Spec("fpfh_weight", "Share of FPFH in the dbenet descriptor, in [0, 1) (0: the network alone; "
         "-1: the model's own, recorded in its JSON)", "descriptor", "fpfh_weight", (-1.0, 0.999),
         to_field=_weight_or_none, from_field=_none_to_negative),
    Spec("viewpoint", "Where FPFH normals face: origin (the cloud's frame is its sensor's) or estimate "
         "(estimated from the cloud: for clouds in a map or re-posed frame)", "descriptor", "viewpoint",
         choices=get_args(core_config.ViewpointMode)),
    Spec("min_range", "Points closer than this to the sensor are dropped (metres)", "voxel", "min_range", (0.0, 1e4)),
    Spec("max_range", "Points farther than this from the sensor are dropped (metres, .inf: none)", "voxel",
         "max_range", (0.0, INF)),
    Spec("max_points", "Random subsample to at most this many points after range cropping (0: all)", "voxel",
         "max_points", (0, 100_000_000), to_field=_count_or_none, from_field=_none_to_zero),
    Spec("num_keypoints", "Keypoints sampled per cloud before feature matching (0: all)", "match", "num_keypoints",
         (0, 100_000_000), to_field=_count_or_none, from_field=_none_to_zero),
    Spec("mutual_filter", "Keep only mutual nearest-neighbour feature matches", "match", "mutual"),
    Spec("ransac_max_iterations", "RANSAC iteration cap", "ransac", "max_iterations", (1, 100_000_000)),
    Spec("ransac_confidence", "RANSAC confidence for early termination", "ransac", "confidence", (0.0, 1.0)),
    Spec("ransac_distance", "RANSAC inlier distance (metres)", "ransac", "distance_factor", (1e-4, 100.0),
         to_field=_metres_to_factor, from_field=_factor_to_metres),
    Spec("ransac_time_budget", "Wall-time budget of RANSAC (seconds)", "ransac", "time_budget_s", (0.001, 600.0)),
    Spec("refine", "Refinement after RANSAC: none or point_to_plane (ICP)", "refine", "method",
         choices=get_args(core_config.RefineMethod)),
    Spec("min_inliers", "Gate: RANSAC inlier correspondences that accept an estimate on their own", "gates",
         "min_inliers", (0, 100_000_000)),
    Spec("min_inliers_with_overlap", "Gate: fewer inlier correspondences that suffice when the refined overlap "
         "passes min_overlap and the ambiguity was measured (no motion prior)", "gates", "min_inliers_with_overlap",
         (0, 100_000_000)),
    Spec("min_overlap", "Gate: refined overlap (fraction of source keypoints within the inlier distance) that "
         "makes up for fewer than min_inliers correspondences", "gates", "min_overlap", (0.0, 1.0)),
    Spec("min_overlap_points", "Gate: source keypoints within the inlier distance that make up for fewer than "
         "min_inliers correspondences", "gates", "min_overlap_points", (0, 100_000_000)),
    Spec("min_fitness", "Gate: minimum fitness (inliers / source points)", "gates", "min_fitness", (0.0, 1.0)),
    Spec("max_inlier_rmse", "Gate: maximum inlier RMSE (metres)", "gates", "max_inlier_rmse_factor", (1e-4, 100.0),
         to_field=_metres_to_factor, from_field=_factor_to_metres),
    Spec("max_ambiguity", "Gate: largest overlap of the strongest different pose, refined, over the estimate's "
         "(a repeated structure; a stronger one becomes the estimate); registrations without a motion prior only, "
         "with one the jump gates judge (.inf: not measured, saves a second RANSAC and ICP)", "gates", "max_ambiguity", (1e-3, INF)),
    Spec("max_translation", "Jump gate: largest deviation in translation from the motion prior (metres, .inf: "
         "none); sequential mode only, pair mode has no prior", "gates", "max_translation", (0.0, INF)),
    Spec("max_rotation_deg", "Jump gate: largest deviation in rotation from the motion prior (degrees, .inf: "
         "none); sequential mode only, pair mode has no prior", "gates", "max_rotation_deg", (0.0, INF)),
    # odometry (OdometryConfig)
    Spec("max_consecutive_rejections", "Rejections in a row before ERROR and re-initialisation", "odometry",
         "max_consecutive_rejections", (1, 100_000)),
    Spec("tracking", "hybrid: ICP tracking every scan, the learned registration at start-up, on keyframe checks "
         "and on failure; learned: the learned registration on every scan", "odometry", "tracking",
         choices=get_args(core_config.TrackingMode)),
    Spec("tracking_voxel", "Hybrid: voxel of the tracked scan (metres; the local map uses half)", "odometry",
         "tracking_voxel", (0.01, 10.0)),
    Spec("keyframe_distance", "Hybrid: a new keyframe (and check) every this many metres", "odometry",
         "keyframe_distance", (0.01, 1000.0)),
    Spec("keyframe_seconds", "Hybrid: a new keyframe (and check) at least every this many seconds", "odometry",
         "keyframe_seconds", (0.01, 3600.0)),
    Spec("check_tolerance", "Hybrid: keyframe check disagreement that WARNs and corrects the pose (metres)",
         "odometry", "check_tolerance", (0.0, 100.0)),
    Spec("check_tolerance_deg", "Hybrid: keyframe check disagreement that WARNs and corrects the pose (degrees)",
         "odometry", "check_tolerance_deg", (0.0, 180.0)),
    Spec("gap_periods", "A scan more than this many periods of the stream after the last pose comes after a gap "
         "(WARN, jump gate widened, a keyframe check at once)", "odometry", "gap_periods", (1.0, 1e6)),
    Spec("keyframe_rotation_deg", "Hybrid: a new keyframe (and check) every this many degrees of turn", "odometry",
         "keyframe_rotation_deg", (0.1, 360.0)),
    Spec("jump_sigmas", "Hybrid: a tracked pose departing from the prior by more than this many RMS departures "
         "(per period) must be confirmed from a second seed", "odometry", "jump_sigmas", (0.1, 100.0)),
    Spec("min_information_share", "Hybrid: a direction with less than this share of the information is "
         "unconstrained (degenerate): its motion comes from the prior", "odometry", "min_information_share",
         (0.0, 0.99)),
    Spec("reinitialize_on_frame_change", "Re-initialise (a new sensor) when the clouds' frame_id changes",
         "odometry", "reinitialize_on_frame_change"),
    # outputs (OutputOptions)
    Spec("odom_frame", "Frame of the odometry: the base frame's pose at the first scan", "outputs", "odom_frame"),
    Spec("base_frame", "Child frame of the odometry (REP 105 base_link); empty: the clouds' frame_id "
         "(the sensor is the base)", "outputs", "base_frame"),
    Spec("base_to_sensor", "Pose of the sensor (the clouds' frame) in base_frame: x y z (metres) roll pitch yaw "
         "(radians, fixed axes X, Y, Z as in URDF rpy), i.e. the base_frame -> sensor transform",
         "outputs", "base_to_sensor", length=6, to_field=_to_tuple, from_field=_to_list),
    Spec("publish_tf", "Publish odom_frame -> base_frame on /tf (needs tf2_msgs)", "outputs", "tf"),
    Spec("publish_markers", "Publish the correspondences as a MarkerArray", "outputs", "markers"),
    Spec("publish_aligned", "Publish the source cloud transformed into the target frame", "outputs", "aligned"),
    Spec("max_markers", "Most correspondence lines per MarkerArray", "outputs", "max_markers", (0, 100_000)),
    Spec("map_frame", "Localize mode: frame of the map, the pose and map -> odom", "outputs", "map_frame"),
    Spec("map_cloud_points", "Localize mode: most points of the latched map cloud for RViz (thinned evenly)",
         "outputs", "map_cloud_points", (1, 100_000_000)),
    # the node (NodeOptions)
    Spec("mode", "sequential: odometry from 'points'; pair: register 'source_points' to 'target_points'; "
         "localize: localise 'points' in the prior map at map_path", "node", "mode",
         choices=("sequential", "pair", "localize")),
    Spec("map_path", "Localize mode: a map folder written by 'dbenet map', or its map.pcd", "node", "map_path"),
    Spec("odom_topic", "Localize mode: nav_msgs/Odometry of the odometry running beside the node, for map -> odom "
         "(empty: none, odom is the base itself)", "node", "odom_topic"),
    Spec("odom_tolerance", "Localize mode: largest stamp difference between a scan and the odometry message "
         "used for its map -> odom (seconds)", "node", "odom_tolerance", (0.0, 3600.0)),
    Spec("max_input_points", "Messages with more points than this are refused (guards memory and latency)",
         "node", "max_input_points", (1, 100_000_000)),
    Spec("pair_slop", "Pair mode: largest stamp difference of a source/target pair (seconds)", "node", "pair_slop",
         (0.0, 3600.0)),
    Spec("qos_reliability", "Input QoS: reliable, best_effort, or auto (follow the publishers)", "node",
         "qos_reliability", choices=("reliable", "best_effort", "auto")),
    Spec("qos_depth", "Input QoS history depth (keep last)", "node", "qos_depth", (1, 5)),
    # localize mode (LocalizeConfig): one parameter per field, its default and validation the dataclass's
    *(Spec(f"localize.{item.name}", f"Localize mode: LocalizeConfig.{item.name} (docs/LOCALIZATION.md)",
           "localize", item.name, _numeric_range(getattr(LocalizeConfig(), item.name)))
      for item in dataclasses.fields(LocalizeConfig) if item.name not in LOCALIZE_RUN_CHOICES),
)}

PRESET_PARAMETER = ParameterSpec("preset", "Registration preset giving every registration default", "", "",
                                 choices=tuple(presets.PRESETS))
DEFAULT_PRESET = "outdoor"
REGISTRATION_SECTIONS = tuple(field.name for field in dataclasses.fields(RegistrationConfig))


def default_sections(preset: str, voxel_size: float | None = None, model: str | None = None) -> dict[str, Any]:
    """The default dataclass of every section: the preset's registration sections (with ``model``
    and at its voxel when given, at ``voxel_size`` metres when given), ``odometry``, ``outputs`` and
    ``node``."""
    config = presets.preset(preset)
    if model is not None:
        try:
            config = presets.with_model(config, model, voxel_size)
        except CheckpointError as error:
            raise ParameterError(f"parameter 'model': {error}") from None
    elif voxel_size is not None:
        config = presets.with_voxel_size(config, voxel_size)
    sections = {name: getattr(config, name) for name in REGISTRATION_SECTIONS}
    return {**sections, "odometry": OdometryConfig(), "outputs": OutputOptions(), "node": NodeOptions(),
            "localize": LocalizeConfig()}


def _values_of(sections: Mapping[str, Any]) -> dict[str, Any]:
    voxel_size = sections["voxel"].voxel_size
    return {name: spec.from_field(getattr(sections[spec.section], spec.key), voxel_size)
            for name, spec in PARAMETERS.items()}


def parameter_defaults(preset: str, voxel_size: float | None = None) -> dict[str, Any]:
    """Default value of every parameter of :data:`PARAMETERS` (parameter units: metres, degrees,
    counts with 0 for none) with ``preset`` at ``voxel_size`` when given."""
    return _values_of(default_sections(preset, voxel_size))


def parameter_values(parameters: NodeParameters) -> dict[str, Any]:
    """The parameter values (name -> value) that describe ``parameters``."""
    registration = parameters.registration
    sections = {name: getattr(registration, name) for name in REGISTRATION_SECTIONS}
    return _values_of({**sections, "odometry": parameters.odometry, "outputs": parameters.outputs,
                       "node": parameters.node, "localize": parameters.localize})


def _type_name(value: Any) -> str:
    """"boolean", "integer", "number", "list" or "string": the kind of parameter value ``value`` is."""
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, (list, tuple)):
        return "list"
    return "number" if isinstance(value, float) else "string"


def _accepts(expected: str, value: Any) -> bool:
    if expected == "number":
        return _type_name(value) in ("integer", "number")
    return _type_name(value) == expected


def _device_choice(value: str) -> str:
    return "cuda" if value.startswith("cuda") else value


def check_value(spec: ParameterSpec, value: Any, default: Any = None) -> Any:
    """``value`` when it has the parameter's type and is within ``spec``'s range / choices / length,
    else :class:`ParameterError` naming the parameter.

    The type is the type of ``default`` when given (an integer default takes integers only, a
    number default integers or floats); choices take strings, ranges numbers, lengths lists of
    finite numbers in any case.
    """
    expected = _type_name(default) if default is not None else "string" if spec.choices else None
    if spec.range is not None and expected in (None, "string"):
        expected = "number"
    if spec.length is not None:
        expected = "list"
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
    if spec.length is not None:
        numbers = all(_type_name(item) in ("integer", "number") and math.isfinite(item) for item in value)
        if len(value) != spec.length or not numbers:
            raise ParameterError(f"parameter {spec.name!r} is {list(value)!r}; expected {spec.length} finite numbers")
    return value


def node_parameters(preset: str, values: Mapping[str, Any]) -> NodeParameters:
    """The preset's configuration and the default sections with the parameters in ``values`` applied.

    ``values`` maps names of :data:`PARAMETERS` to parameter values; missing names keep their
    default. Unknown names, values of the wrong type or out of range raise ParameterError.
    """
    check_value(PRESET_PARAMETER, preset)
    if unknown := set(values) - set(PARAMETERS):
        raise ParameterError(f"unknown parameter(s) {sorted(unknown)}; expected some of {sorted(PARAMETERS)}")
    voxel_size = None
    if "voxel_size" in values:
        voxel_size = check_value(PARAMETERS["voxel_size"], values["voxel_size"], 1.0)
    model = check_value(PARAMETERS["model"], values["model"], "") if "model" in values else None
    learned = values.get("descriptor", presets.preset(preset).descriptor.name) == "dbenet"
    sections = default_sections(preset, voxel_size, model if learned else None)
    defaults, voxel_size = _values_of(sections), sections["voxel"].voxel_size
    changes: dict[str, dict[str, Any]] = {}
    for name, value in values.items():
        spec = PARAMETERS[name]
        if name != "voxel_size":
            field = spec.to_field(check_value(spec, value, defaults[name]), voxel_size)
            changes.setdefault(spec.section, {})[spec.key] = field
    sections.update({name: dataclasses.replace(sections[name], **fields) for name, fields in changes.items()})
    outputs = sections["outputs"]
    if any(outputs.base_to_sensor) and not outputs.base_frame:
        raise ParameterError(f"parameter 'base_to_sensor' is {list(outputs.base_to_sensor)} but 'base_frame' is "
                             "empty: name the base frame the extrinsic leads to (e.g. base_link)")
    registration = RegistrationConfig(**{name: sections[name] for name in REGISTRATION_SECTIONS})
    return NodeParameters(preset, registration, sections["odometry"], outputs, sections["node"], sections["localize"])
