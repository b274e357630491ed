"""Benchmark: PointCloud2 decode / encode of a 130k-point cloud, rclpy and rosbags messages.

Each case is timed as the median of repeated runs and reported as a ratio to a reference measured
in the same run: a plain ``np.frombuffer(data, np.uint8).copy()`` of the same message bytes
(one memcpy of the buffer), the least any decoder that returns owned arrays has to do.

    PYTHONPATH=. .venv/bin/python bench/pointcloud2.py --output docs/benchmarks/pointcloud2.md
"""

from __future__ import annotations

import argparse
import os
import platform
import timeit
from collections.abc import Callable
from pathlib import Path

import numpy as np

from msg_tools.messages import jazzy_typestore
from msg_tools.pointcloud2 import decode_pointcloud2, encode_pointcloud2, structured_to_pointcloud2

NUM_POINTS = 131_072
ROWS = 64
ROW_PADDING = 8


def median_seconds(function: Callable[[], object], repeats: int) -> float:
    """Median wall time of one call over ``repeats`` timed calls (after one warm-up)."""
    function()
    return float(np.median(timeit.repeat(function, number=1, repeat=repeats)))


def structured(xyz: np.ndarray, intensity: np.ndarray, order: str, padded: bool) -> np.ndarray:
    """x, y, z, intensity float32 in ``order``; padded adds ring (uint16) and time (float32) in a 32-byte point."""
    float32 = np.dtype(order + "f4")
    names, formats, offsets = ["x", "y", "z", "intensity"], [float32] * 4, [0, 4, 8, 12]
    if padded:
        names += ["ring", "time"]
        formats += [np.dtype(order + "u2"), float32]
        offsets += [16, 20]
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": 32 if padded else 16})
    points = np.zeros(len(xyz), dtype=dtype)
    for axis, name in enumerate("xyz"):
        points[name] = xyz[:, axis]
    points["intensity"] = intensity
    return points


def run(repeats: int) -> list[tuple[str, float, float]]:
    rng = np.random.default_rng(0)
    xyz = rng.normal(scale=20.0, size=(NUM_POINTS, 3)).astype(np.float32)
    intensity = rng.uniform(0, 255, NUM_POINTS).astype(np.float32)
    with_nan = xyz.copy()
    with_nan[rng.random(NUM_POINTS) < 0.1] = np.nan
    store = jazzy_typestore()
    packed = structured(xyz, intensity, "<", False)

    def message(points: np.ndarray, flavour=store, row_padding: int = 0):
        return structured_to_pointcloud2(points, stamp_ns=0, frame_id="lidar", row_padding=row_padding, flavour=flavour)

    cases = {
        "decode rclpy, packed x,y,z,intensity (16 B)": message(packed, "rclpy"),
        "decode rosbags, packed x,y,z,intensity (16 B)": message(packed),
        "decode rosbags, padded 32 B with ring, time": message(structured(xyz, intensity, "<", True)),
        "decode rosbags, big-endian packed": message(structured(xyz, intensity, ">", False)),
        f"decode rosbags, organised {ROWS} rows, {ROW_PADDING} B row padding": message(
            packed.reshape(ROWS, -1), row_padding=ROW_PADDING
        ),
        "decode rosbags, 10 % NaN rows dropped": message(structured(with_nan, intensity, "<", False)),
    }
    results = []
    for name, msg in cases.items():
        reference = median_seconds(lambda msg=msg: np.frombuffer(msg.data, np.uint8).copy(), repeats)
        seconds = median_seconds(lambda msg=msg: decode_pointcloud2(msg), repeats)
        results.append((name, seconds, reference))
    for flavour_name, flavour in (("rclpy", "rclpy"), ("rosbags", store)):
        reference_msg = encode_pointcloud2(xyz, stamp_ns=0, frame_id="lidar", intensity=intensity, flavour=flavour)
        reference = median_seconds(lambda m=reference_msg: np.frombuffer(m.data, np.uint8).copy(), repeats)
        seconds = median_seconds(
            lambda f=flavour: encode_pointcloud2(xyz, stamp_ns=0, frame_id="lidar", intensity=intensity, flavour=f),
            repeats,
        )
        results.append((f"encode {flavour_name}, x,y,z,intensity", seconds, reference))
    return results


def markdown(results: list[tuple[str, float, float]], repeats: int) -> str:
    lines = [
        "# PointCloud2 decode / encode benchmark",
        "",
        f"{NUM_POINTS} points (x, y, z, intensity float32 unless stated), median of {repeats} runs.",
        "Reference: `np.frombuffer(msg.data, np.uint8).copy()` of the same message bytes, measured in the",
        "same run (a single memcpy of the buffer). Decoding returns owned `xyz` [N,3] float32 and",
        "`intensity` arrays; `fields` is a zero-copy view of the message buffer when no row is dropped",
        "and rows are unpadded (organised clouds with row padding and dropped rows cost a copy).",
        "",
        "Command: `PYTHONPATH=. .venv/bin/python bench/pointcloud2.py --output docs/benchmarks/pointcloud2.md`",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPU cores (shared), no GPU; Python "
        f"{platform.python_version()}, numpy {np.__version__}; "
        f"1-minute load average {os.getloadavg()[0]:.1f} at the end",
        "(the machine is shared: absolute times vary by 2x between runs, the ratios less).",
        "",
        "| case | time (ms) | reference copy (ms) | ratio to reference |",
        "|---|---:|---:|---:|",
    ]
    lines += [f"| {name} | {s * 1e3:.2f} | {r * 1e3:.3f} | {s / r:.1f} |" for name, s, r in results]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--output", type=Path, help="write the markdown table here as well")
    args = parser.parse_args()
    table = markdown(run(args.repeats), args.repeats)
    print(table)
    if args.output:
        args.output.write_text(table)


if __name__ == "__main__":
    main()
