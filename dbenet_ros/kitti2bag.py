"""kitti2bag: a KITTI odometry sequence folder -> a rosbag2 bag (mcap or sqlite3, version 9).

Topics (all stamps = sequence start time + times.txt, header stamp = bag time):

- ``/kitti/velo/pointcloud`` sensor_msgs/PointCloud2, frame ``velo_link``, fields x, y, z, i
  (float32, point_step 16): the .bin scan unchanged, point for point;
- ``/kitti/ground_truth/pose`` geometry_msgs/PoseStamped and ``/kitti/ground_truth/odometry``
  nav_msgs/Odometry (frame ``world``, child ``velo_link``, zero covariance: ground truth), when
  poses exist. KITTI poses are cam0 poses P_i; the velodyne pose written is
  ``inv(Tr) @ P_i @ Tr`` with ``Tr`` = calib "Tr" (velodyne -> cam0), so ``world`` is the
  velodyne frame of the first scan;
- ``/tf_static`` velo_link -> cam0 (inv(Tr)), offered transient-local, once at the first stamp.

The bag is written as ``.NAME.partial`` beside OUTPUT_BAG and renamed at the end (its storage file
named as rosbag2 names it, ``NAME_0.mcap`` / ``NAME_0.db3``, mcap chunks with CRCs): a scan that
cannot be read (a .bin whose size is not a whole number of points) stops the conversion with exit
status 2 and leaves nothing behind. A 0-byte .bin (a scan the logger never wrote) is skipped, with
its pose, a warning and a count in the summary line. A .bin cut at a whole point cannot be told
from a shorter scan.
"""

from __future__ import annotations

import argparse
import shutil
import signal
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dbenet_core.datasets.kitti import KittiSequence
from dbenet_core.errors import EXIT_BAD_INPUT, InputError, report_input_error
from msg_tools.bags import STORAGE_PLUGINS, BagError, BagWriter
from msg_tools.messages import NANOSECONDS_PER_SECOND
from msg_tools.pointcloud2 import encode_pointcloud2
from msg_tools.poses import odometry, pose_stamped, tf_message, transform_stamped

POINTCLOUD_TOPIC = "/kitti/velo/pointcloud"
POSE_TOPIC = "/kitti/ground_truth/pose"
ODOMETRY_TOPIC = "/kitti/ground_truth/odometry"
TF_STATIC_TOPIC = "/tf_static"
VELO_FRAME = "velo_link"
CAMERA_FRAME = "cam0"
WORLD_FRAME = "world"


@dataclass
class Conversion:
    """What a conversion wrote: scans written, and the indices of the 0-byte scans skipped."""

    written: int
    empty_skipped: list[int]


def convert(
    sequence: KittiSequence, output_bag: Path | str, storage: str = "mcap", start_time_s: float = 0.0
) -> Conversion:
    """Write ``sequence`` to a new bag at ``output_bag``.

    The bag is written under a temporary name beside it and renamed at the end, so an unreadable
    scan (KittiError) or any failure leaves nothing at ``output_bag`` and no partial bag. A 0-byte
    .bin (a scan the logger did not write) is skipped with its pose, with a warning, and counted."""
    output_bag = Path(output_bag)
    if output_bag.exists():
        raise BagError(f"output bag already exists: {output_bag}")
    partial = output_bag.with_name(f".{output_bag.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    try:
        conversion = _write(sequence, partial, output_bag.name, storage, start_time_s)
        partial.rename(output_bag)
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    return conversion


def _write(sequence: KittiSequence, output_bag: Path, name: str, storage: str, start_time_s: float
           ) -> Conversion:
    stamps_ns = np.round((start_time_s + sequence.times) * NANOSECONDS_PER_SECOND).astype(np.int64)
    poses_velo = sequence.poses_velo
    empty = []
    with BagWriter(output_bag, storage=storage, name=name) as bag:
        store = bag.typestore
        calibration = transform_stamped(
            np.linalg.inv(sequence.Tr),
            stamp_ns=int(stamps_ns[0]),
            frame_id=VELO_FRAME,
            child_frame_id=CAMERA_FRAME,
            flavour=store,
        )
        bag.write(TF_STATIC_TOPIC, tf_message([calibration], flavour=store), int(stamps_ns[0]))
        for index in tqdm(range(len(sequence)), desc="kitti2bag", unit="scan"):
            stamp_ns = int(stamps_ns[index])
            if sequence.scan_paths[index].stat().st_size == 0:
                print(f"kitti2bag: warning: {sequence.scan_paths[index]} is empty (0 bytes); scan {index} skipped",
                      file=sys.stderr)
                empty.append(index)
                continue
            scan = sequence.scan(index)
            cloud = encode_pointcloud2(
                scan[:, :3], stamp_ns=stamp_ns, frame_id=VELO_FRAME, extra_fields={"i": scan[:, 3]}, flavour=store
            )
            bag.write(POINTCLOUD_TOPIC, cloud, stamp_ns)
            if poses_velo is None:
                continue
            pose = poses_velo[index]
            bag.write(POSE_TOPIC, pose_stamped(pose, stamp_ns=stamp_ns, frame_id=WORLD_FRAME, flavour=store), stamp_ns)
            ground_truth = odometry(
                pose,
                np.zeros((6, 6)),
                stamp_ns=stamp_ns,
                frame_id=WORLD_FRAME,
                child_frame_id=VELO_FRAME,
                flavour=store,
            )
            bag.write(ODOMETRY_TOPIC, ground_truth, stamp_ns)
    return Conversion(len(sequence) - len(empty), empty)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kitti2bag", description=__doc__.split("\n\n")[0])
    parser.add_argument("sequence_dir", type=Path, help="KITTI sequence folder (velodyne/, times.txt, calib.txt)")
    parser.add_argument("output_bag", type=Path, help="rosbag2 directory to create (must not exist)")
    parser.add_argument("--storage", choices=sorted(STORAGE_PLUGINS), default="mcap", help="storage plugin")
    parser.add_argument(
        "--poses", type=Path, default=None, help="KITTI pose file (default: ../../poses/<seq>.txt when present)"
    )
    parser.add_argument(
        "--start-time", type=float, default=0.0, help="seconds added to times.txt for the stamps (default 0)"
    )
    return parser


class _Interrupted(KeyboardInterrupt):
    """SIGTERM during a conversion: unwinds it, as Ctrl-C does, so that the partial bag is removed."""

    def __init__(self, exit_code: int = 130) -> None:
        super().__init__()
        self.exit_code = exit_code


def _interrupt(number: int, _frame: object) -> None:
    raise _Interrupted(128 + number)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point; returns the exit status (0 on success, 2 on bad input, 130 / 143
    after SIGINT / SIGTERM, which leave no bag and no partial bag behind)."""
    args = _parser().parse_args(argv)
    if not args.start_time >= 0:
        print(f"kitti2bag: error: --start-time must be non-negative, got {args.start_time}", file=sys.stderr)
        return EXIT_BAD_INPUT
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        sequence = KittiSequence.from_dir(args.sequence_dir, args.poses)
        conversion = convert(sequence, args.output_bag, storage=args.storage, start_time_s=args.start_time)
    except InputError as err:
        return report_input_error("kitti2bag", err)
    except KeyboardInterrupt as stop:  # Ctrl-C, or SIGTERM through _interrupt
        print(f"kitti2bag: interrupted; no bag written at {args.output_bag}", file=sys.stderr)
        return getattr(stop, "exit_code", 130)
    finally:
        signal.signal(signal.SIGTERM, previous)
    poses = "with" if sequence.poses_camera is not None else "without"
    skipped = f", skipped {len(conversion.empty_skipped)} empty scans" if conversion.empty_skipped else ""
    print(f"kitti2bag: wrote {conversion.written} scans {poses} ground-truth poses to {args.output_bag} "
          f"({args.storage}){skipped}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
