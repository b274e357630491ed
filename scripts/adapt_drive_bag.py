"""Write a synthetic LiDAR drive as a rosbag2 for ``dbenet adapt`` measurements (docs/MODELS.md,
"Adapting to your sensor"): a 16-beam sensor (VLP-16 layout, -15 to +15 deg) mounted 0.6 m over
the road with a 60 m range, unlike the 64-beam, 1.73 m, 100 m sensor of the shipped outdoor model.

Topics: ``/points`` PointCloud2 (frame ``lidar``) and ``/ground_truth/pose`` PoseStamped (frame
``world``, the sensor's exact pose), stamps = 1 s + scan time.

Usage: ``python scripts/adapt_drive_bag.py OUTPUT_BAG [--scans 100] [--seed 11]``
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dbenet_core.synthetic import generate_drive
from msg_tools.bags import BagWriter
from msg_tools.messages import jazzy_typestore
from msg_tools.pointcloud2 import encode_pointcloud2
from msg_tools.poses import pose_stamped

SENSOR = {"num_beams": 16, "elevation_max_deg": 15.0, "elevation_min_deg": -15.0, "azimuth_resolution_deg": 0.2,
          "sensor_height": 0.6, "max_range": 60.0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", type=Path)
    parser.add_argument("--scans", type=int, default=100)
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--speed", type=float, default=8.0, help="m/s at 10 Hz")
    args = parser.parse_args()
    drive = generate_drive(num_scans=args.scans, seed=args.seed, speed=args.speed, progress=True, **SENSOR)
    store = jazzy_typestore()
    with BagWriter(args.bag) as bag:
        for scan, pose, time in zip(drive.scans, drive.poses, drive.times):
            stamp = 10**9 + round(float(time) * 1e9)
            bag.write("/points", encode_pointcloud2(scan[:, :3], stamp_ns=stamp, frame_id="lidar", flavour=store), stamp)
            bag.write("/ground_truth/pose", pose_stamped(pose, stamp_ns=stamp, frame_id="world", flavour=store), stamp)


if __name__ == "__main__":
    main()
