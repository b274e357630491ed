"""The sequences of bench/odometry.py: the synthetic drive, the Hilti OS0 walk (keyframes and at
its own rate), the drive's street at several rates, the degenerate scenes, and the fault cases on
the drive's first scans (and their recovery figures). :func:`build` makes the ones named by their
short names (:data:`CASES`).
"""

from __future__ import annotations

import argparse
import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from dbenet_core.config import OdometryConfig
from dbenet_core.datasets.kitti import read_poses, read_times, read_velodyne_bin
from dbenet_core.datasets.paths import shared_data_folder
from dbenet_core.geometry import invert_transform, make_transform, motion_magnitude, transform_points
from dbenet_core.synthetic import generate_drive

ROOT = Path(__file__).resolve().parents[1]
TRAIN = shared_data_folder() / "train"
HILTI, HILTI_RATE = TRAIN / "hilti_os0", TRAIN / "hilti_os0_rate"
QUARTER_TURN = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
KIDNAP_FAR, KIDNAP_NEAR = make_transform(QUARTER_TURN, [20.0, 0.0, 0.0]), make_transform(QUARTER_TURN, [12.6, 0.0, 0.0])
GAP_SCANS, POOR_SCANS, GROUND_Z = 20, 10, -1.3
RATES_HZ = (2, 10, 20)
DEGENERATE_KINDS = ("corridor", "tunnel", "ground")
RECOVERED_M, RECOVERED_DEG = 0.3, 1.0
SYNTHETIC_RANGE, SYNTHETIC_VOXEL = 80.0, 0.5
DEGENERATE_RANGE, DEGENERATE_VOXEL = 50.0, 0.25  # generate_degenerate's 32-beam lidar reaches 50 m; a 4 m corridor


@dataclass
class Sequence:
    """Scans [N, 3] (sensor frames), their stamps (s) and true poses T_world_sensor; the sensor's
    settings for the peers (max range, voxel m) and the odometry configuration for dbenet.
    ``fault``: a fault case (run with the fault methods; ``fault_start``: the first scan after the
    fault, for the recovery figures); ``drift``: report the largest error and the 2-sigma shortfall."""

    name: str
    scans: list[np.ndarray]
    stamps: np.ndarray
    truth: np.ndarray
    max_range: float = SYNTHETIC_RANGE
    gicp_voxel: float = SYNTHETIC_VOXEL
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    fault: bool = False
    fault_start: int | None = None
    drift: bool = False


def synthetic(name: str, drive, **options) -> Sequence:
    """A Sequence of a synthetic ``Drive`` (xyz of its scans), the synthetic sensor's settings."""
    return Sequence(name, [scan[:, :3] for scan in drive.scans], np.asarray(drive.times), np.asarray(drive.poses),
                    **options)


@functools.cache
def drive_sequence(num_scans: int) -> Sequence:
    """The synthetic drive (10 Hz); made once, the fault cases use its first scans."""
    return synthetic(f"synthetic drive ({num_scans} scans)", generate_drive(num_scans, seed=0))


def kitti_sequence(folder: Path, name: str, odometry: OdometryConfig | None = None) -> Sequence | None:
    """A KITTI-layout sequence (velodyne/*.bin, poses.txt, times.txt) of the OS0 (40 m, GICP voxel
    0.25 m), ``name`` with ``{scans}`` for the count; None, with the reason printed, when the folder is absent."""
    if not (folder / "velodyne").is_dir():
        print(f"skipping {folder.name}: {folder / 'velodyne'} is absent")
        return None
    scans = [read_velodyne_bin(path)[:, :3] for path in sorted((folder / "velodyne").glob("*.bin"))]
    return Sequence(name.format(scans=len(scans)), scans, read_times(folder / "times.txt"),
                    read_poses(folder / "poses.txt"), 40.0, 0.25, odometry or OdometryConfig())


def hilti_sequence() -> Sequence | None:
    # 1.5 s between keyframes: the prior must extrapolate that far (as in the yardstick's walk), keyframes every 2 m.
    odometry = OdometryConfig(tracking_voxel=0.5, keyframe_distance=2.0,
                              keyframe_seconds=5.0)
    return kitti_sequence(HILTI, "Hilti OS0 keyframes ({scans} scans, 1.5 s apart)", odometry)


def hilti_rate_sequence() -> Sequence | None:
    """The same walk at the sensor's rate (0.5 s apart), dbenet at its default configuration."""
    return kitti_sequence(HILTI_RATE, "Hilti OS0 at its own rate ({scans} scans, 0.5 s apart; default OdometryConfig)")


def rate_sequence(rate_hz: int, seconds: float) -> Sequence:
    """The drive's street for ``seconds`` at ``rate_hz`` (seconds x rate + 1 scans)."""
    num_scans = int(round(seconds * rate_hz)) + 1
    return synthetic(f"synthetic drive at {rate_hz} Hz ({seconds:g} s, {num_scans} scans)",
                     generate_drive(num_scans, seed=0, rate_hz=float(rate_hz)))


def degenerate_sequence(kind: str, num_scans: int) -> Sequence | None:
    """A degenerate scene (dbenet_core.synthetic.generate_degenerate) at 10 Hz; None, with the
    reason printed, when the generator cannot be imported."""
    try:
        from dbenet_core.synthetic import generate_degenerate  # imported here: the rest runs without it
    except ImportError as error:
        print(f"skipping {kind}: generate_degenerate is not available ({error})")
        return None
    return synthetic(f"degenerate: {kind} ({num_scans} scans, 10 Hz)",
                     generate_degenerate(kind, num_scans=num_scans, rate_hz=10.0, seed=0), max_range=DEGENERATE_RANGE,
                     gicp_voxel=DEGENERATE_VOXEL, drift=True)


def first_scans(sequence: Sequence, count: int) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    return sequence.scans[:count], sequence.stamps[:count], sequence.truth[:count]


def kidnap(sequence: Sequence, count: int, transform: np.ndarray, name: str, drift: bool = False) -> Sequence:
    """From scan ``count // 2`` on, the sensor is at truth @ ``transform`` (its points moved)."""
    start = count // 2
    scans, stamps, truth = first_scans(sequence, count)
    away = invert_transform(transform)
    moved = [scan if i < start else transform_points(scan, away) for i, scan in enumerate(scans)]
    moved_truth = np.array([pose if i < start else pose @ transform for i, pose in enumerate(truth)])
    return Sequence(name, moved, stamps, moved_truth, fault=True, fault_start=start, drift=drift)


def gap(sequence: Sequence, count: int) -> Sequence:
    start = count // 2
    scans, stamps, truth = first_scans(sequence, count)
    kept = [i for i in range(count) if not start <= i < start + GAP_SCANS]
    return Sequence(f"gap of {GAP_SCANS} scans (2 s)", [scans[i] for i in kept], stamps[kept], truth[kept],
                    fault=True, fault_start=start)


def feature_poor(sequence: Sequence, count: int) -> Sequence:
    start = count // 2
    scans, stamps, truth = first_scans(sequence, count)
    poor = [scan if not start <= i < start + POOR_SCANS else scan[scan[:, 2] < GROUND_Z] for i, scan in enumerate(scans)]
    return Sequence(f"feature-poor: {POOR_SCANS} ground-only scans", poor, stamps, truth, fault=True,
                    fault_start=start + POOR_SCANS)


Builder = Callable[[argparse.Namespace], "Sequence | None"]
CASES: dict[str, Builder] = {
    "drive": lambda args: drive_sequence(args.scans),
    "hilti": lambda args: hilti_sequence(),
    "hilti_rate": lambda args: hilti_rate_sequence(),
    **{f"rate{rate}": lambda args, rate=rate: rate_sequence(rate, args.rate_seconds) for rate in RATES_HZ},
    **{kind: lambda args, kind=kind: degenerate_sequence(kind, args.degenerate_scans)
       for kind in DEGENERATE_KINDS},
    "kidnap": lambda args: kidnap(drive_sequence(args.scans), args.fault_scans, KIDNAP_NEAR,
                                  "kidnap 12.6 m / 90 deg (10 Hz)", drift=True),
    "kidnap20": lambda args: kidnap(drive_sequence(args.scans), args.fault_scans, KIDNAP_FAR, "kidnap 20 m / 90 deg"),
    "gap": lambda args: gap(drive_sequence(args.scans), args.fault_scans),
    "poor": lambda args: feature_poor(drive_sequence(args.scans), args.fault_scans),
}


def build(names: list[str], args: argparse.Namespace) -> dict[str, Sequence]:
    """The sequences named (short name: Sequence), the absent ones left out."""
    made = {name: CASES[name](args) for name in names}
    return {name: sequence for name, sequence in made.items() if sequence is not None}


def rate_agreement(sequences: dict[str, Sequence]) -> dict[str, object] | None:
    """End positions (world) of the rate cases and their largest distance from one another: the
    same street and path at every rate should end at the same place."""
    ends = {name: sequence.truth[-1][:3, 3] for name, sequence in sequences.items() if name.startswith("rate")}
    if len(ends) < 2:
        return None
    points = np.array(list(ends.values()))
    spread = max(float(np.linalg.norm(a - b)) for a in points for b in points)
    return {"end_positions_m": {name: end.round(3).tolist() for name, end in ends.items()}, "spread_m": spread}


def recovery(run, sequence: Sequence) -> dict[str, object]:
    """Scans after the fault until the motion from the last good scan is right (None: never), and
    the error of that motion at the last scan."""
    good = sequence.fault_start - 1

    def error(index: int) -> tuple[float, float]:
        estimate = invert_transform(run.poses[good]) @ run.poses[index]
        truth = invert_transform(sequence.truth[good]) @ sequence.truth[index]
        rotation_deg, translation = motion_magnitude(invert_transform(truth) @ estimate)
        return translation, rotation_deg

    right = [index for index in range(sequence.fault_start, len(run.poses))
             if error(index)[0] < RECOVERED_M and error(index)[1] < RECOVERED_DEG]
    final = error(len(run.poses) - 1)
    return {"recovered_after_scans": None if not right else right[0] - sequence.fault_start + 1,
            "final_error_m": final[0], "final_error_deg": final[1]}
