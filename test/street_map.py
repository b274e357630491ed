"""A synthetic street mapped from its true poses, for the localisation tests (the library's and the
node's): the first pass of a drive written as a rosbag2, mapped at 0.1 m with ``build_map`` and
described with FPFH (fast, no network); a second pass through it, 1.5 m to the left and 2.5 m ahead."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from bag_helpers import write_clouds_bag
from dbenet_core.geometry import make_transform
from dbenet_core.localization import SubmapLayout, build_map, describe_submaps, read_map, write_map
from dbenet_core.presets import preset
from dbenet_core.synthetic import generate_drive
from dbenet_core.synthetic.sensors import Raycaster, SpinningLidar
from dbenet_core.trajectory import Trajectory

LAYOUT = SubmapLayout(spacing=10.0, radius=30.0)
SECOND_PASS = make_transform(np.eye(3), [2.5, 1.5, 0.0])  # the second pass, in the first pass's sensor frame
AZIMUTH_RESOLUTION_DEG = 0.72  # a quarter of the HDL-64's columns


def fpfh_outdoor():
    """The outdoor preset with the FPFH descriptor."""
    config = preset("outdoor")
    return config.replace(descriptor=dataclasses.replace(config.descriptor, name="fpfh"))


def stamps_of(times: np.ndarray) -> list[int]:
    """Header stamps (ns) of drive times (s), 1 s after the epoch."""
    return [10**9 + round(float(t) * 1e9) for t in times]


def build_street(folder: Path, scans: int, seed: int = 3):
    """(drive, prior map, described map): ``scans`` scans at 2 Hz and 10 m/s mapped into ``folder``/map."""
    drive = generate_drive(num_scans=scans, seed=seed, rate_hz=2.0, azimuth_resolution_deg=AZIMUTH_RESOLUTION_DEG)
    stamps = stamps_of(drive.times)
    write_clouds_bag(folder / "bag", drive.scans, stamps)
    build = build_map(folder / "bag", fpfh_outdoor(), poses=Trajectory(stamps, drive.poses), voxel=0.1)
    write_map(folder / "map", build)
    prior_map = read_map(folder / "map")
    return drive, prior_map, describe_submaps(prior_map, fpfh_outdoor(), layout=LAYOUT)


def second_pass(drive, indices) -> list[tuple[np.ndarray, np.ndarray]]:
    """(scan [N, 3], true T_map_sensor) of the second pass at the first pass's ``indices``."""
    lidar = SpinningLidar(azimuth_resolution_deg=AZIMUTH_RESOLUTION_DEG)
    raycaster, rng = Raycaster(drive.mesh), np.random.default_rng(1)
    poses = [drive.poses[i] @ SECOND_PASS for i in indices]
    return [(lidar.scan(raycaster, pose, rng)[:, :3], pose) for pose in poses]


def other_street(scans: int = 2):
    """A drive of another street (another seed): scans from outside the map."""
    return generate_drive(num_scans=scans, seed=11, rate_hz=2.0, azimuth_resolution_deg=AZIMUTH_RESOLUTION_DEG)
