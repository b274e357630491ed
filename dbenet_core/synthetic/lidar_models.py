"""Real spinning-LiDAR models: beam layouts (elevation tables), column counts, ranges, noise, dropouts.

Sources (../shared/SENSORS_AND_TRAINING.md section 3): Velodyne default calibrations
(valgur/velodyne_decoder ``calib_db.cpp``), the HDL-64E spec summary, Ouster's OS0 field of view and
column modes, the CARLA ray-drop defaults; the OS0's minimum range and vertical span are those seen
in ``../shared/data/train/hilti_os0`` (1.75 m, -44.7 .. +45.5 degrees).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dbenet_core.synthetic.errors import SyntheticError
from dbenet_core.synthetic.sensors import SpinningLidar


def _hdl64e_elevations() -> tuple[float, ...]:
    """HDL-64E (KITTI): two blocks of 32 lasers, the upper +2.0 .. -8.33 deg (1/3 deg apart), the
    lower -8.83 .. -24.83 deg (about 1/2 deg apart), upper block first."""
    return tuple(np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.83, 32)]).round(3))


def _vlp32c_elevations() -> tuple[float, ...]:
    """VLP-32C: -25 .. +15 deg, dense (about 0.33 deg) between -4 and +1.7 deg, sparse at the ends."""
    dense = np.linspace(1.67, -4.0, 18)
    upper = np.array([15.0, 10.33, 7.0, 4.67, 3.33, 2.33])
    lower = np.array([-4.67, -5.33, -7.0, -8.33, -11.31, -15.0, -19.58, -25.0])
    return tuple(np.concatenate([upper, dense, lower]).round(3))


LIDAR_MODELS: dict[str, SpinningLidar] = {
    # Velodyne HDL-64E S2 as mounted on the KITTI car: ~120 m, +-2 cm, 10 Hz, about 2000 columns.
    # The car's body (4.1 x 1.7 m, 1 m high, the sensor 1.73 m up) hides the ground within 3.7-4.6 m, as in KITTI.
    "hdl64": SpinningLidar(elevations_deg=_hdl64e_elevations(), azimuth_resolution_deg=0.18, min_range=2.0,
                           max_range=120.0, range_noise=0.02, dropout=0.02, attenuation=0.004,
                           ego_box=((-2.2, -0.85, -1.45), (1.9, 0.85, -0.73))),
    # Velodyne HDL-32E (nuScenes): -30.67 .. +10.67 deg in 1.33 deg steps, 0.16 deg columns at 10 Hz.
    "hdl32": SpinningLidar(elevations_deg=tuple(np.linspace(10.67, -30.67, 32).round(3)),
                           azimuth_resolution_deg=0.16, min_range=1.0, max_range=100.0, range_noise=0.02,
                           dropout=0.03, attenuation=0.004),
    # Velodyne VLP-32C: non-uniform layout concentrated near the horizon.
    "vlp32": SpinningLidar(elevations_deg=_vlp32c_elevations(), azimuth_resolution_deg=0.2, min_range=1.0,
                           max_range=200.0, range_noise=0.03, dropout=0.03, attenuation=0.004),
    # Velodyne VLP-16 (Puck): -15 .. +15 deg in 2 deg steps, 0.2 deg columns at 10 Hz, +-3 cm.
    "vlp16": SpinningLidar(elevations_deg=tuple(np.linspace(15.0, -15.0, 16)), azimuth_resolution_deg=0.2,
                           min_range=1.0, max_range=100.0, range_noise=0.03, dropout=0.03, attenuation=0.004),
    # Ouster OS0-64: 90 deg vertical field of view with uniformly spaced beams, 2048 columns at 10 Hz,
    # short range (the Hilti data's farthest return is 44 m, its scans keep about 60 % of the 131,072
    # rays); the handheld rig cuts returns under 1.75 m.
    "os0-64": SpinningLidar(elevations_deg=tuple(np.linspace(45.5, -44.7, 64).round(3)),
                            azimuth_resolution_deg=360.0 / 2048, min_range=1.75, max_range=50.0, range_noise=0.015,
                            dropout=0.1, attenuation=0.03),
}


def lidar_model(name: str, **overrides) -> SpinningLidar:
    """A copy of the LiDAR model ``name`` (a key of :data:`LIDAR_MODELS`) with fields of
    :class:`SpinningLidar` replaced by ``overrides`` (e.g. ``azimuth_resolution_deg=0.72``)."""
    if name not in LIDAR_MODELS:
        raise SyntheticError(f"unknown LiDAR model {name!r}; expected one of {sorted(LIDAR_MODELS)}")
    fields = {f.name for f in dataclasses.fields(SpinningLidar)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise SyntheticError(f"unknown LiDAR option(s) {unknown}; expected some of {sorted(fields)}")
    return dataclasses.replace(LIDAR_MODELS[name], **overrides)
