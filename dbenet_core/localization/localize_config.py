"""Settings of localisation in a prior map (:class:`dbenet_core.localization.localizer.Localizer`);
every default lives here. Metres, degrees, scans."""

from __future__ import annotations

from dataclasses import dataclass, fields

from dbenet_core.config import ConfigError


@dataclass(frozen=True)
class LocalizeConfig:
    """How a scan is localised in the map.

    Global search: the submaps are ranked by how well the scan's height-binned occupancy lays
    on theirs over every yaw and shift (:mod:`.place_search`, each submap's best alignment a
    pose guess); the best ``candidates`` are registered in that order, and the search stops at
    the first accepted. With ``pair_alias_search`` each registration runs the pair's own alias
    search and ambiguity gate (:mod:`dbenet_core.modes`; about 0.5-1.5 s a candidate with FPFH on
    the shared cores), which lets the gates accept ``gates.min_inliers_with_overlap`` inliers;
    without, the rivals below are the only alias search and the pair needs ``gates.min_inliers``. Its rivals are the place search's alignments (a few a submap)
    that score at least ``rival_score`` of the best score and lie more than
    ``distinct_translation`` m or ``distinct_rotation_deg`` from the fix and from each other: the
    ``max_rivals`` best of them are aligned to the map by GICP, and the search refuses when one has more than ``max_ambiguity`` of the fix's map
    overlap (the fraction of scan keypoints within the refinement distance of a map point), or
    when the fix overlaps the map less than ``min_map_overlap``.

    Tracking: GICP against the whole map (prepared once); a tracked pose more than ``max_jump`` m or
    ``max_jump_deg`` from both the constant-velocity prior and the last pose is a tracking failure
    (the prior overshoots when a turn stops; docs/LOCALIZATION.md has the measurements behind 45 deg),
    except on the first scan after a fix, whose motion is unknown (its health checks judge it); so is one that leaves
    less than ``min_tracking_overlap`` of its points within the refinement distance of the map
    (GICP's own fitness, at the tracking voxel, accepts a kidnapped scan laid on a similar street:
    in a street GICP converges onto a wrong alignment of the ground and walls as readily as onto
    the right one, and a kidnap must not be tracked). Every ``check_every`` tracked scans (0:
    never) the learned registration against the ``check_submaps`` nearest submaps, from the
    tracked pose, must agree within ``check_tolerance`` m / ``check_tolerance_deg``, else the
    localiser is lost; ``check_asynchronous``: the check runs on a worker thread and its outcome
    is taken at a later scan (the node: tracking does not wait for it), else in line
    (deterministic: replay, tests).

    Covariance floors (standard deviations): ``fix_sigma`` m / ``fix_sigma_deg`` for a global fix,
    ``tracking_sigma`` m / ``tracking_sigma_deg`` for a tracked scan.
    """

    candidates: int = 3
    rival_score: float = 0.8
    max_rivals: int = 4
    pair_alias_search: bool = True
    distinct_translation: float = 2.0
    distinct_rotation_deg: float = 10.0
    max_ambiguity: float = 0.85
    min_map_overlap: float = 0.3
    max_jump: float = 1.5
    max_jump_deg: float = 45.0
    min_tracking_overlap: float = 0.8
    check_every: int = 10
    check_submaps: int = 2
    check_tolerance: float = 1.0
    check_tolerance_deg: float = 5.0
    check_asynchronous: bool = False
    fix_sigma: float = 0.3
    fix_sigma_deg: float = 2.0
    tracking_sigma: float = 0.05
    tracking_sigma_deg: float = 0.5

    def __post_init__(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            if item.type == "bool":
                if not isinstance(value, bool):
                    raise ConfigError(f"localize.{item.name} must be true or false, got {value!r}")
            elif item.type == "int":
                if isinstance(value, bool) or not isinstance(value, int) or value < (0 if item.name == "check_every" else 1):
                    raise ConfigError(f"localize.{item.name} must be an integer of at least "
                                      f"{0 if item.name == 'check_every' else 1}, got {value!r}")
            elif isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ConfigError(f"localize.{item.name} must be a positive number, got {value!r}")
        for name in ("rival_score", "max_ambiguity", "min_map_overlap", "min_tracking_overlap"):
            if getattr(self, name) > 1.0:
                raise ConfigError(f"localize.{name} must be a fraction in (0, 1], got {getattr(self, name)!r}")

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
