"""Settings of localisation in a prior map (:class:`dbenet_core.localization.localizer.Localizer`);
every default lives here. Metres, degrees, scans."""

from __future__ import annotations

from dataclasses import dataclass, fields

from dbenet_core.config import ConfigError


@dataclass(frozen=True)
class LocalizeConfig:
    """How a scan is localised in the map.

    Global search: the ``candidates`` submaps that share the most mutual descriptor matches with
    ``rank_keypoints`` of the scan's descriptors (a seeded sample) are registered against (the
    ranking costs about 0.4 s a submap of 20,000 keypoints on one core with FPFH); two
    accepted poses more than ``distinct_translation`` m or ``distinct_rotation_deg`` apart are
    distinct, and the search refuses when the second has more than ``max_ambiguity`` of the
    best's map overlap (the fraction of scan keypoints within the refinement distance of a map
    point), or when the best overlaps the map less than ``min_map_overlap``.

    Tracking: GICP against the map within ``local_map_radius`` m of the pose, cropped again when
    the pose has moved ``local_map_refresh`` m; a tracked pose more than ``max_jump`` m or
    ``max_jump_deg`` from the constant-velocity prior is a tracking failure (not on the first scan
    after a fix, whose motion is unknown: its health checks judge it), and so is one that leaves
    less than ``min_tracking_overlap`` of its points within the refinement distance of the map
    (GICP's own fitness, at the tracking voxel, accepts a kidnapped scan laid on a similar street) (in a street GICP
    converges onto a wrong alignment of the ground and walls as readily as onto the right one,
    and a kidnap must not be tracked). Every ``check_every`` tracked scans (0: never) the
    learned registration against the ``check_submaps`` nearest submaps, from the tracked pose,
    must agree within ``check_tolerance`` m / ``check_tolerance_deg``, else the localiser is lost.

    Covariance floors (standard deviations): ``fix_sigma`` m / ``fix_sigma_deg`` for a global fix,
    ``tracking_sigma`` m / ``tracking_sigma_deg`` for a tracked scan.
    """

    candidates: int = 3
    rank_keypoints: int = 1000
    distinct_translation: float = 2.0
    distinct_rotation_deg: float = 10.0
    max_ambiguity: float = 0.85
    min_map_overlap: float = 0.3
    local_map_radius: float = 50.0
    local_map_refresh: float = 10.0
    max_jump: float = 1.5
    max_jump_deg: float = 15.0
    min_tracking_overlap: float = 0.8
    check_every: int = 10
    check_submaps: int = 2
    check_tolerance: float = 1.0
    check_tolerance_deg: float = 5.0
    fix_sigma: float = 0.3
    fix_sigma_deg: float = 2.0
    tracking_sigma: float = 0.05
    tracking_sigma_deg: float = 0.5

    def __post_init__(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            if item.type == "int":
                if isinstance(value, bool) or not isinstance(value, int) or value < (0 if item.name == "check_every" else 1):
                    raise ConfigError(f"localize.{item.name} must be an integer of at least "
                                      f"{0 if item.name == 'check_every' else 1}, got {value!r}")
            elif isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ConfigError(f"localize.{item.name} must be a positive number, got {value!r}")
        for name in ("max_ambiguity", "min_map_overlap", "min_tracking_overlap"):
            if getattr(self, name) > 1.0:
                raise ConfigError(f"localize.{name} must be a fraction in (0, 1], got {getattr(self, name)!r}")
        if self.local_map_refresh >= self.local_map_radius:
            raise ConfigError(f"localize.local_map_refresh ({self.local_map_refresh} m) must be below "
                              f"local_map_radius ({self.local_map_radius} m)")

    @property
    def distinct(self) -> tuple[float, float]:
        """(m, deg): two poses closer than this are the same fix."""
        return self.distinct_translation, self.distinct_rotation_deg

    @property
    def jump_limits(self) -> tuple[float, float]:
        """(m, deg): the largest departure of a tracked pose from its prior."""
        return self.max_jump, self.max_jump_deg

    @property
    def check_limits(self) -> tuple[float, float]:
        """(m, deg): the largest disagreement of a periodic check that tracking survives."""
        return self.check_tolerance, self.check_tolerance_deg
