"""Typed configuration of the registration pipeline: the dataclasses, their defaults and their
validation (the named presets are in :mod:`dbenet_core.presets`).

Every default lives here and only here. Distances that scale with the voxel size are stored as
factors (multiples of ``VoxelConfig.voxel_size``) so that changing the voxel size keeps a preset
consistent; the ``*_distance`` properties of :class:`RegistrationConfig` return metres.

The measurements behind these values are in docs/PRESETS.md.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

from dbenet_core.errors import InputError

DescriptorName = Literal["dbenet", "fpfh"]
ViewpointMode = Literal["origin", "estimate"]
VIEWPOINT_MODES = ("origin", "estimate")
RefineMethod = Literal["none", "point_to_plane"]


class ConfigError(InputError):
    """A configuration value or section that cannot be used (also a ``ValueError``)."""


def _check_optional_count(name: str, value: Any) -> None:
    """Raise :class:`ConfigError` unless ``value`` is None or an int of at least 1."""
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ConfigError(f"{name} must be None or an integer of at least 1, got {value!r}")


def check_viewpoint_mode(name: str, value: Any) -> None:
    """Raise :class:`ConfigError` unless ``value`` is one of :data:`VIEWPOINT_MODES`."""
    if value not in VIEWPOINT_MODES:
        raise ConfigError(f"{name} must be one of {VIEWPOINT_MODES}, got {value!r}")


@dataclass
class VoxelConfig:
    """Input conditioning: voxel size and range / size limits, all in metres."""

    voxel_size: float = 0.025
    min_range: float = 0.0
    max_range: float = math.inf
    max_points: int | None = None


@dataclass
class DescriptorConfig:
    """Which descriptor to compute and with what model.

    ``model`` is a shipped model name (``indoor``, ``outdoor``) or a checkpoint path; it is used by
    the ``dbenet`` descriptor only. FPFH radii are multiples of the voxel size.

    ``threads``: torch intra-op threads for the network, the feature matching and RANSAC. Torch's
    setting is process-wide and taken by each thread at its first torch call, so the library never
    changes it: the process's entry point (the node at start-up, before its worker thread starts;
    ``replay``; ``dbenet eval real``) applies it once with
    :func:`~dbenet_core.descriptors.set_torch_threads`. None leaves torch's setting (one per core).
    Where other processes share the cores, as on a robot's computer, 1 is the robust choice
    (docs/benchmarks/threads.md).

    ``fpfh_weight``: share of FPFH in the ``dbenet`` descriptor (see
    :class:`dbenet_core.model.config.ModelConfig`); None takes the model's, 0 is the network alone.

    ``viewpoint``: where the normals of FPFH (and of the model's FPFH head) face. ``origin``: the
    cloud's frame origin, the sensor of a scan in its own frame. ``estimate``:
    :func:`dbenet_core.pointcloud.estimate_viewpoint`, for clouds whose frame is not the camera's
    (fragments re-posed or fused in a map frame); the ``indoor`` preset's choice.

    ``rescale``: the ``dbenet`` descriptor at a voxel size other than the model's (its JSON's
    ``voxel_size``) scales the cloud by model voxel / voxel, so the network sees the geometry at
    another scale; False refuses such a mismatch (a preset takes its model's voxel).
    """

    name: DescriptorName = "dbenet"
    model: str = "indoor"
    device: str = "cpu"
    threads: int | None = None
    fpfh_normal_radius_factor: float = 2.0
    fpfh_feature_radius_factor: float = 5.0
    fpfh_max_nn_normal: int = 30
    fpfh_max_nn_feature: int = 100
    fpfh_weight: float | None = None
    viewpoint: ViewpointMode = "origin"
    rescale: bool = False

    def __post_init__(self) -> None:
        _check_optional_count("descriptor.threads", self.threads)
        if not isinstance(self.rescale, bool):
            raise ConfigError(f"descriptor.rescale must be true or false, got {self.rescale!r}")
        check_viewpoint_mode("descriptor.viewpoint", self.viewpoint)
        if self.fpfh_weight is not None and not 0.0 <= self.fpfh_weight < 1.0:
            raise ConfigError(f"descriptor.fpfh_weight must be None or in [0, 1), got {self.fpfh_weight!r}")


@dataclass
class MatchConfig:
    """Feature matching: mutual nearest neighbours between ``num_keypoints`` keypoints sampled at
    random (seeded) on each side; ``None`` matches every keypoint.

    5000 is the 3DMatch protocol's sample. Matching cost grows with the product of the two counts;
    fewer matches mean fewer RANSAC inliers (docs/PRESETS.md has the figures).
    """

    mutual: bool = True
    num_keypoints: int | None = 5000
    seed: int = 0

    def __post_init__(self) -> None:
        _check_optional_count("match.num_keypoints", self.num_keypoints)


@dataclass
class RansacConfig:
    """Correspondence RANSAC (:func:`dbenet_core.ransac.ransac`; the settings of Open3D's
    ``registration_ransac_based_on_correspondence`` with EdgeLength + Distance checkers).

    ``distance_factor`` x voxel is the inlier distance in metres; ``max_iterations`` caps the
    samples drawn. ``time_budget_s`` bounds the wall time of the estimation (checked between
    batches of hypotheses).
    """

    distance_factor: float = 1.5
    ransac_n: int = 3
    max_iterations: int = 100_000
    confidence: float = 0.999
    time_budget_s: float = 5.0
    edge_length_threshold: float = 0.9
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.confidence <= 1.0:
            raise ConfigError(f"ransac.confidence must be in [0, 1], got {self.confidence!r}")


@dataclass
class RefineConfig:
    """Optional ICP refinement after RANSAC; ``distance_factor`` x voxel in metres. Target normals
    from at most ``normal_max_nn`` neighbours within ``normal_radius_factor`` x voxel (Open3D's
    usual 30: enough for a stable plane fit, bounded cost in dense clouds)."""

    method: RefineMethod = "none"
    distance_factor: float = 1.0
    max_iterations: int = 30
    normal_radius_factor: float = 2.0
    normal_max_nn: int = 30


@dataclass
class GateConfig:
    """Acceptance gates (:func:`dbenet_core.gates.check_gates`); a registration failing any of
    them is not accepted. Counts are of keypoints and correspondences; the overlap is a fraction.

    ``min_inliers`` correspondences within the RANSAC distance accept an estimate on their own.
    Fewer, down to ``min_inliers_with_overlap`` (no effect above ``min_inliers``), are enough when the refined estimate overlaps the
    clouds: at least ``min_overlap`` of the source keypoints (and ``min_overlap_points`` of them)
    land within the inlier distance of a target keypoint, and the ambiguity was measured (pairs,
    not sequential mode). Wide baselines leave few descriptor matches but a large overlap.
    ``min_fitness`` is the smallest overlap accepted at all.
    ``max_inlier_rmse_factor`` x voxel is the largest accepted inlier RMSE in metres; it rejects
    anything only when below the inlier distance the RMSE is measured at.
    ``max_ambiguity``, when finite, searches for the strongest pose that differs from the estimate
    (:func:`dbenet_core.ransac.second_mode`), refines it, and rejects the estimate when that pose
    overlaps the clouds more than this fraction of the estimate's overlap; when it overlaps them
    more than the estimate, it becomes the estimate. ``math.inf`` skips the search. A prior
    (sequential mode) picks the mode instead; ``max_translation`` (metres) and ``max_rotation_deg``
    then bound the jump from it. docs/PRESETS.md has how each value was set.
    """

    min_inliers: int = 30
    min_inliers_with_overlap: int = 30
    min_overlap: float = 0.3
    min_overlap_points: int = 300
    min_fitness: float = 0.05
    max_inlier_rmse_factor: float = 1.0
    max_ambiguity: float = 0.85
    max_translation: float = math.inf
    max_rotation_deg: float = math.inf

    def __post_init__(self) -> None:
        if not self.max_ambiguity > 0.0:
            raise ConfigError(f"gates.max_ambiguity must be positive (math.inf: not measured), got {self.max_ambiguity!r}")
        for name in ("min_inliers", "min_inliers_with_overlap", "min_overlap_points"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"gates.{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("min_overlap", "min_fitness"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"gates.{name} must be a fraction in [0, 1], got {getattr(self, name)!r}")


@dataclass
class RegistrationConfig:
    """The whole pipeline: voxel -> descriptors -> matching -> RANSAC -> refinement -> gates."""

    voxel: VoxelConfig = field(default_factory=VoxelConfig)
    descriptor: DescriptorConfig = field(default_factory=DescriptorConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    ransac: RansacConfig = field(default_factory=RansacConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    gates: GateConfig = field(default_factory=GateConfig)

    @property
    def voxel_size(self) -> float:
        return self.voxel.voxel_size

    @property
    def ransac_distance(self) -> float:
        """RANSAC inlier distance in metres."""
        return self.ransac.distance_factor * self.voxel.voxel_size

    @property
    def refine_distance(self) -> float:
        """ICP correspondence distance in metres."""
        return self.refine.distance_factor * self.voxel.voxel_size

    @property
    def max_inlier_rmse(self) -> float:
        """Largest accepted inlier RMSE in metres."""
        return self.gates.max_inlier_rmse_factor * self.voxel.voxel_size

    def replace(self, **sections: Any) -> "RegistrationConfig":
        """Return a copy with whole sections replaced, e.g. ``cfg.replace(voxel=VoxelConfig(0.05))``."""
        return dataclasses.replace(self, **sections)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "RegistrationConfig":
        """Build from a nested dict (e.g. parsed YAML); unknown keys raise :class:`ConfigError`."""
        kinds = {f.name: f.default_factory for f in dataclasses.fields(cls)}  # type: ignore[misc]
        sections = {}
        for name, values in data.items():
            if name not in kinds:
                raise ConfigError(f"unknown configuration section {name!r}; expected one of {sorted(kinds)}")
            section_cls = type(kinds[name]())
            known = {f.name for f in dataclasses.fields(section_cls)}
            unknown = set(values) - known
            if unknown:
                raise ConfigError(f"unknown keys in section {name!r}: {sorted(unknown)}")
            sections[name] = section_cls(**values)
        return cls(**sections)


TrackingMode = Literal["hybrid", "learned"]


@dataclass
class OdometryConfig:
    """Sequential odometry (:class:`dbenet_core.odometry.Odometry`); metres, degrees, seconds.
    Nothing assumes a scan rate: times are in periods of the stream where a rate matters.

    ``tracking``: ``hybrid`` tracks every scan with ICP against a local map of keyframes
    (:mod:`dbenet_core.tracking`) and runs the learned global registration at start-up, on
    keyframes as a check against the previous keyframe, and when tracking fails; ``learned``
    registers every scan globally.

    Tracking: scans downsampled to ``tracking_voxel`` m (the source) and the map to half of it;
    the map holds the last ``map_keyframes`` keyframes; a keyframe every ``keyframe_distance`` m,
    ``keyframe_rotation_deg`` or ``keyframe_seconds`` (at least two periods). The ICP
    correspondence distance is 3 sigma of KISS-ICP's adaptive threshold, starting at
    ``initial_threshold`` m; motions below ``min_motion`` m do not update it. A tracked scan fails
    when fewer than ``min_fitness`` of its points find a map point or the inlier RMSE exceeds
    ``max_rmse`` m. Along a direction whose share of the information is below
    ``min_information_share`` (:mod:`dbenet_core.degeneracy`; a corridor, open ground) the motion
    comes from the prior, with a WARN, and its standard deviation grows with the time t travelled
    blind as sigma_v t + a t^2 / 2 (:mod:`dbenet_core.odometry.blind`): sigma_v is the prior's RMS
    departure per second, or ``blind_speed`` m/s (``blind_turn_rate_deg``) when the segment never
    observed that motion; a is ``blind_acceleration`` m/s^2 (``blind_angular_acceleration_deg``).
    A tracked step's standard deviation is at least ``step_sigma_fraction`` of its motion on each
    axis (ICP's own covariance is overconfident along weakly constrained directions).

    Jump gate: a tracked pose that departs from the prior by more than ``jump_sigmas`` times the
    RMS departure of recent tracked scans (at least ``max_correction`` m / ``max_correction_deg``),
    per period elapsed, stands only when tracking from a second seed converges to the same pose.

    Checks: a keyframe's global estimate that differs from the tracker by more than
    ``check_tolerance`` m or ``check_tolerance_deg`` is a WARN and corrects the pose.
    Recovery after a tracking failure also tries the scan turned by each of ``recovery_yaws_deg``
    about its z axis (the learned descriptors are not invariant to large turns: docs/ROS.md).

    Streams: a scan more than ``gap_periods`` periods after the last pose comes after a gap (a WARN,
    the jump gate widened, a keyframe check at once). ``reinitialize_on_frame_change``: a new
    frame_id is a new sensor. After ``max_consecutive_rejections`` failed scans in a row the next
    scan starts a new segment; after that many stamps in a row that do not advance, so does the
    stream's next scan.
    """

    tracking: TrackingMode = "hybrid"
    tracking_voxel: float = 1.0
    map_keyframes: int = 5
    keyframe_distance: float = 5.0
    keyframe_rotation_deg: float = 20.0
    keyframe_seconds: float = 2.0
    initial_threshold: float = 2.0
    min_motion: float = 0.1
    icp_iterations: int = 20
    threads: int = 1
    min_fitness: float = 0.5
    max_rmse: float = 0.6
    min_information_share: float = 0.01
    step_sigma_fraction: float = 0.1
    blind_speed: float = 10.0
    blind_turn_rate_deg: float = 90.0
    blind_acceleration: float = 1.0
    blind_angular_acceleration_deg: float = 10.0
    jump_sigmas: float = 3.0
    max_correction: float = 1.0
    max_correction_deg: float = 5.0
    check_tolerance: float = 0.3
    check_tolerance_deg: float = 1.0
    gap_periods: float = 3.0
    reinitialize_on_frame_change: bool = True
    max_consecutive_rejections: int = 5
    recovery_yaws_deg: tuple[float, ...] = (90.0, 180.0, 270.0)

    def __post_init__(self) -> None:
        if self.tracking not in get_args(TrackingMode):
            raise ConfigError(f"odometry.tracking must be one of {list(get_args(TrackingMode))}, got {self.tracking!r}")
        for name in ("tracking_voxel", "keyframe_distance", "keyframe_rotation_deg", "keyframe_seconds",
                     "initial_threshold", "max_rmse", "jump_sigmas", "gap_periods"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"odometry.{name} must be positive, got {getattr(self, name)!r}")
        for name in ("step_sigma_fraction", "blind_speed", "blind_turn_rate_deg", "blind_acceleration", "blind_angular_acceleration_deg",
                     "max_correction", "max_correction_deg", "check_tolerance",
                     "check_tolerance_deg"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"odometry.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.min_information_share < 1.0:
            raise ConfigError(f"odometry.min_information_share must be in [0, 1), got {self.min_information_share!r}")
        for name in ("map_keyframes", "icp_iterations", "threads", "max_consecutive_rejections"):
            _check_optional_count(f"odometry.{name}", getattr(self, name))
