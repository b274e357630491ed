"""Prior maps for localisation: build a voxel map from a bag, read it back, describe its submaps once.

Frames: the map frame is the frame of the poses the map was built from (a pose file's or pose
topic's world frame, or the first scan's sensor frame for the project's odometry); points are
float64 metres in it. A submap's pose is T_map_submap, its points and features in the submap frame.

- :func:`build_map` (:mod:`.map_build`) -> :class:`MapBuild`; :func:`write_map` / :func:`read_map`
  (:mod:`.map_files`) -> :class:`PriorMap`: map.pcd, trajectory_tum.txt, map.json, map.png;
- :func:`describe_submaps` (:mod:`.description`) -> :class:`DescribedMap` of :class:`Submap`
  (:mod:`.submaps`, :class:`SubmapLayout`), cached beside the map (:mod:`.submap_cache`);
- :class:`Localizer` (:mod:`.localizer`, :class:`LocalizeConfig`) -> :class:`LocalizeStep`: a scan's
  pose in the map from a global fix (:mod:`.global_fix`) or tracking (:mod:`.map_tracking`).

The names are imported from their modules at first use, so that importing this package (the
command line reads :data:`DEFAULT_MAP_VOXEL`) loads neither the bag reader nor the registration.
docs/LOCALIZATION.md describes the command line (``dbenet map``), the files and the costs.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

DEFAULT_MAP_VOXEL = 0.1  # m: fine enough for scan-to-map tracking; about 24 bytes of map.pcd a voxel

_MODULE_OF = {
    "DescribedMap": "description", "describe_submaps": "description", "MapError": "errors",
    "MapBuild": "map_build", "build_map": "map_build", "MAP_FILES": "map_files", "PriorMap": "map_files",
    "check_map_folder": "map_files", "read_map": "map_files", "write_map": "map_files", "Submap": "submaps",
    "SubmapLayout": "submaps", "submap_points": "submaps", "LocalizeConfig": "localize_config",
    "Localizer": "localizer", "LocalizeStep": "localizer",
}
__all__ = ["DEFAULT_MAP_VOXEL", *sorted(_MODULE_OF)]


def __getattr__(name: str) -> Any:
    if name not in _MODULE_OF:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(import_module(f"{__name__}.{_MODULE_OF[name]}"), name)
