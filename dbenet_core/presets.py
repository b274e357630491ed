"""The named presets of :class:`~dbenet_core.config.RegistrationConfig` and ``--preset auto``.

Presets (../shared/DESIGN.md section 3), each at the voxel its shipped model was trained at (read
from the model's JSON, :func:`dbenet_core.checkpoints.model_config`):
- ``indoor``: 3DMatch-like depth fragments (the ``indoor`` model: 0.025 m), RANSAC distance
  1.5 x voxel, ransac_n 3.
- ``outdoor``: KITTI-like LiDAR scans (the ``outdoor`` model: 0.3 m), RANSAC distance 1.0 x voxel,
  ransac_n 4, point-to-plane ICP refinement on (RANSAC on 0.3 m voxels under-estimates a motion).

:func:`choose_preset` picks one from the clouds' extent and spacing; :func:`with_voxel_size`
moves a preset to another voxel size, :func:`with_model` to another model (and its voxel). The
measurements behind these values are in docs/PRESETS.md.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from dbenet_core.config import (ConfigError, DescriptorConfig, GateConfig, MatchConfig, RansacConfig, RefineConfig,
                                RegistrationConfig, VoxelConfig)


def indoor() -> RegistrationConfig:
    """Preset for 3DMatch-like indoor fragments (the indoor model's voxel); normals face an estimated viewpoint
    (``descriptor.viewpoint``), so re-posed or map-frame fragments describe as in the camera frame.

    10000 keypoints per fragment: with 5000, fewer estimates pass the 30-inlier gate on real
    3DMatch pairs (docs/PRESETS.md).
    """
    return RegistrationConfig(
        voxel=VoxelConfig(voxel_size=model_voxel("indoor")),
        descriptor=DescriptorConfig(model="indoor", viewpoint="estimate"),
        match=MatchConfig(num_keypoints=10_000),
        ransac=RansacConfig(distance_factor=1.5, ransac_n=3),
    )


def outdoor() -> RegistrationConfig:
    """Preset for KITTI-like LiDAR scans (the outdoor model's voxel)."""
    return RegistrationConfig(
        voxel=VoxelConfig(voxel_size=model_voxel("outdoor"), min_range=2.0, max_range=80.0),
        descriptor=DescriptorConfig(model="outdoor"),
        ransac=RansacConfig(distance_factor=1.0, ransac_n=4),
        refine=RefineConfig(method="point_to_plane"),
        gates=GateConfig(max_inlier_rmse_factor=0.7, min_inliers_with_overlap=25),
    )


PRESETS = {"indoor": indoor, "outdoor": outdoor}


def model_voxel(model: str) -> float:
    """Metres: the voxel size ``model`` (a shipped name or a checkpoint path) was trained at, from its
    JSON. Imported here, not at the top: the checkpoints bring torch, which a command line that only
    lists the presets does not need."""
    from dbenet_core.checkpoints import model_config

    return model_config(model).voxel_size


def preset(name: str) -> RegistrationConfig:
    """Return a fresh copy of the named preset (``indoor`` or ``outdoor``)."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}") from None


INDOOR_MAX_EXTENT = 20.0
"""Metres: a cloud wider than a large room (1st-99th percentile box diagonal) is a LiDAR scan;
3DMatch fragments span 4 m, a KITTI scan 98 m."""
INDOOR_MAX_SPACING = 0.1
"""Metres: points sparser than four indoor voxels (median nearest-neighbour distance) leave the
2.5 cm voxels of the indoor preset without neighbours; 3DMatch fragments: 1.2-1.3 cm."""
SPACING_SAMPLE = 2000
"""Points whose nearest neighbour is measured for the spacing: the median settles long before."""


@dataclass(frozen=True)
class PresetChoice:
    """The preset that ``--preset auto`` chose and what it was chosen from (metres)."""

    name: str
    extent: float
    spacing: float

    def describe(self) -> str:
        return f"{self.name} (auto: extent {self.extent:.3g} m, spacing {self.spacing:.3g} m)"


def choose_preset(*clouds: Any) -> PresetChoice:
    """Pick ``outdoor`` or ``indoor`` for ``[N, 3]`` clouds (metres) from their size and density.

    ``extent`` is the largest diagonal of a cloud's 1st-99th percentile box (stray points do not
    count), ``spacing`` the largest median nearest-neighbour distance over :data:`SPACING_SAMPLE`
    points of each cloud (seeded). Outdoor when ``extent > INDOOR_MAX_EXTENT`` or ``spacing >
    INDOOR_MAX_SPACING``: the indoor preset's 2.5 cm voxels on a 100 m scan are slow and wrong,
    the outdoor preset's 30 cm voxels on a 4 m fragment leave too few keypoints.
    """
    import numpy as np
    from scipy.spatial import cKDTree

    extents, spacings = [], []
    for points in clouds:
        points = np.asarray(points, dtype=np.float64)[:, :3]
        points = points[np.isfinite(points).all(axis=1)]
        if len(points) < 2:
            raise ConfigError(f"--preset auto needs at least 2 finite points per cloud, got {len(points)}")
        low, high = np.percentile(points, [1, 99], axis=0)
        extents.append(float(np.linalg.norm(high - low)))
        sample = points[np.random.default_rng(0).choice(len(points), min(SPACING_SAMPLE, len(points)), replace=False)]
        distances, _ = cKDTree(points).query(sample, k=2)
        spacings.append(float(np.median(distances[:, 1])))
    extent, spacing = max(extents), max(spacings)
    name = "outdoor" if extent > INDOOR_MAX_EXTENT or spacing > INDOOR_MAX_SPACING else "indoor"
    return PresetChoice(name, extent, spacing)


def with_voxel_size(config: RegistrationConfig, voxel_size: float) -> RegistrationConfig:
    """Copy of ``config`` at another voxel size (metres); voxel-relative distances follow."""
    if not voxel_size > 0:
        raise ConfigError(f"voxel_size must be positive, got {voxel_size}")
    return config.replace(voxel=dataclasses.replace(config.voxel, voxel_size=float(voxel_size)))


def with_model(config: RegistrationConfig, model: str, voxel_size: float | None = None) -> RegistrationConfig:
    """Copy of ``config`` describing with ``model`` (a shipped name or a checkpoint path) at the voxel
    the model was trained at, or at ``voxel_size`` (metres) when given (which the ``dbenet``
    descriptor refuses unless ``descriptor.rescale``). CheckpointError when the model's metadata
    cannot be read."""
    config = config.replace(descriptor=dataclasses.replace(config.descriptor, model=str(model)))
    return with_voxel_size(config, model_voxel(model) if voxel_size is None else voxel_size)
