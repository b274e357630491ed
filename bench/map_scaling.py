"""Benchmark: how a prior map's build (``dbenet map``) and its submap description grow with the map.

Maps: synthetic street drives of ``--lengths`` metres (10 m/s at 10 Hz, one HDL-64-like scan a
metre, the ground truth as the bag's pose topic) and the real Hilti OS0 walk at its own rate
(90 scans, 30 m, its poses as the pose topic; with ``--odometry`` also mapped by the project's
odometry). Each stage runs in its own process, timed, its peak resident memory measured by GNU
time (``/usr/bin/time -f %M``):

- build: ``dbenet map BAG --out DIR --pose-topic /kitti/ground_truth/pose`` (``--voxel``);
- describe: ``describe_submaps`` of the map (``--descriptor``, the outdoor preset, one torch
  thread), once on an empty cache (a miss, which writes it), once more in a new process (a hit).

    .venv/bin/python bench/map_scaling.py --lengths 100 200 400 --out docs/benchmarks/map_scaling.md
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from dbenet_core.datasets.kitti import KittiSequence
from dbenet_core.datasets.paths import shared_data_folder
from dbenet_core.synthetic import generate_drive, write_kitti_sequence
from dbenet_ros.kitti2bag import POSE_TOPIC, convert

ROOT = Path(__file__).resolve().parents[1]
HILTI_RATE = shared_data_folder() / "train" / "hilti_os0_rate"
DESCRIBE = """
import json, sys
import torch
torch.set_num_threads(1)
import dataclasses
from dbenet_core.presets import preset
from dbenet_core.localization import describe_submaps, read_map
config = preset("outdoor")
config = config.replace(descriptor=dataclasses.replace(config.descriptor, name=sys.argv[2]))
described = describe_submaps(read_map(sys.argv[1]), config)
print(json.dumps({"hit": described.cache_hit, "seconds": described.seconds, "submaps": len(described.submaps),
                  "keypoints": sum(len(s.features.keypoints) for s in described.submaps)}))
"""
MEBIBYTE = 1 << 20
TIME = "/usr/bin/time"


def measured(command: list[str]) -> tuple[float, float, str]:
    """(wall seconds, peak resident MiB, stdout) of ``command`` run in its own process. The peak
    comes from GNU time (``%M``): a child forked from this process would report this process's
    size at the fork as its own peak (Linux keeps the high-water mark across exec)."""
    started = time.perf_counter()
    completed = subprocess.run([TIME, "-f", "peak_kib %M", *command], capture_output=True, text=True,
                               env={**os.environ, "PYTHONPATH": str(ROOT)})
    seconds = time.perf_counter() - started
    if completed.returncode:
        raise RuntimeError(f"{' '.join(command)} failed ({completed.returncode}): {completed.stderr[-2000:]}")
    peak_kib = int(completed.stderr.strip().splitlines()[-1].split()[-1])
    return seconds, peak_kib / 1024, completed.stdout


def drive_bag(work: Path, length_m: int, seed: int) -> Path:
    """A bag of a synthetic street drive of ``length_m`` metres with its ground-truth pose topic."""
    drive = generate_drive(num_scans=length_m + 1, seed=seed, speed=10.0, rate_hz=10.0)
    sequence = write_kitti_sequence(drive, work / f"drive{length_m}")
    bag = work / f"drive{length_m}_bag"  # a rosbag2 folder named *.bag is taken for a ROS 1 file by rosbags
    convert(sequence, bag)
    return bag


def hilti_bag(work: Path) -> Path:
    bag = work / "hilti_bag"
    convert(KittiSequence.from_dir(HILTI_RATE, HILTI_RATE / "poses.txt"), bag)
    return bag


def run_case(name: str, bag: Path, work: Path, voxel: float, descriptor: str, odometry: bool = False) -> dict:
    """Build the map of ``bag`` and describe it twice; the figures of each stage."""
    out = work / f"{name}.map"
    poses = [] if odometry else ["--pose-topic", POSE_TOPIC]
    build = [sys.executable, "-m", "dbenet_core.cli", "map", str(bag), "--out", str(out), "--voxel", str(voxel),
             "--no-progress", *poses, *(["--descriptor", descriptor] if odometry else [])]
    build_s, build_mib, _ = measured(build)
    metadata = json.loads((out / "map.json").read_text())
    row = {"case": name, "path_m": metadata["path_length_m"], "scans": metadata["scans_used"],
           "points_read": metadata["points_read"], "voxels": metadata["points"],
           "map_mib": (out / "map.pcd").stat().st_size / MEBIBYTE, "build_s": build_s, "build_mib": build_mib}
    if odometry:
        return row
    for stage in ("miss", "hit"):
        seconds, mib, stdout = measured([sys.executable, "-c", DESCRIBE, str(out), descriptor])
        figures = json.loads(stdout.strip().splitlines()[-1])
        assert figures["hit"] == (stage == "hit"), (name, stage, figures)
        row.update({f"{stage}_s": seconds, f"{stage}_mib": mib, f"{stage}_in_call_s": figures["seconds"],
                    "submaps": figures["submaps"], "keypoints": figures["keypoints"]})
    row["cache_mib"] = (out / "submaps.npz").stat().st_size / MEBIBYTE
    return row


def markdown(rows: list[dict], options: argparse.Namespace) -> str:
    header = ("| map | path (m) | scans | points read | voxels | map.pcd (MiB) | build (s) | build peak (MiB) "
              "| submaps | keypoints | describe (s) | describe peak (MiB) | cache (MiB) | restart, cache hit (s) |")
    lines = ["# Prior maps: build and description against the map's size", "",
             f"`{' '.join(['.venv/bin/python bench/map_scaling.py', *sys.argv[1:]])}` "
             f"({time.strftime('%Y-%m-%d', time.gmtime())}; docs/LOCALIZATION.md reads the figures). "
             f"Voxel {options.voxel:g} m, descriptor {options.descriptor} (outdoor preset, 1 torch thread), "
             "submaps every 10 m, radius 30 m; each stage in its own process (wall time, peak resident memory).",
             "", header, "|" + "---|" * (header.count("|") - 1)]
    for row in rows:
        describe = (f"{row['submaps']} | {row['keypoints']} | {row['miss_s']:.1f} | {row['miss_mib']:.0f} | "
                    f"{row['cache_mib']:.1f} | {row['hit_s']:.1f} ({row['hit_in_call_s']:.2f} in the call)"
                    if "submaps" in row else "- | - | - | - | - | -")
        lines.append(f"| {row['case']} | {row['path_m']:.0f} | {row['scans']} | {row['points_read'] / 1e6:.1f} M | "
                     f"{row['voxels']} | {row['map_mib']:.1f} | {row['build_s']:.1f} | {row['build_mib']:.0f} | "
                     f"{describe} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--lengths", type=int, nargs="*", default=[100, 200, 400], help="synthetic drives (m)")
    parser.add_argument("--voxel", type=float, default=0.1, help="map voxel (m)")
    parser.add_argument("--descriptor", choices=["dbenet", "fpfh"], default="dbenet")
    parser.add_argument("--odometry", action="store_true", help="also map the Hilti walk by the odometry")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--out", type=Path, help="write the Markdown table here")
    options = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="map_scaling_") as folder:
        work = Path(folder)
        if HILTI_RATE.is_dir():
            bag = hilti_bag(work)
            rows.append(run_case("Hilti OS0 walk (poses)", bag, work, options.voxel, options.descriptor))
            if options.odometry:
                rows.append(run_case("Hilti OS0 walk (odometry)", bag, work, options.voxel, options.descriptor, True))
        for length in options.lengths:
            bag = drive_bag(work, length, options.seed)
            rows.append(run_case(f"street drive {length} m", bag, work, options.voxel, options.descriptor))
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
            for item in (bag, work / f"drive{length}"):
                shutil.rmtree(item)  # the bag (0.8 GB at 400 m) and its KITTI copy; the map stays
    text = markdown(rows, options)
    print(text)
    if options.out:
        options.out.write_text(text)


if __name__ == "__main__":
    main()
