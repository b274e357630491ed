"""``dbenet synth indoor|outdoor``: generate synthetic data sets on disk, in parallel processes.

    dbenet synth outdoor --out DIR --sequences 100 --scans 100 --workers 2 [--site street|industrial|mixed]
        [--sensor hdl64|hdl32|vlp32|vlp16|os0-64|mixed] [--seed 0] [--first-sequence 0]
    dbenet synth indoor --out DIR --scenes 300 --fragments 8 --workers 2 [--layout train|test] [--seed 0]

Item k (room k, sequence k) depends only on (seed, k), whatever ``--workers``; finished items are
skipped on a re-run. Also runnable as ``python -m dbenet_core.synthetic.cli``. Exit status 0 on
success, 2 on bad input.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Sequence

from dbenet_core.errors import InputError, report_input_error

EXIT_OK = 0
SENSORS = ("hdl64", "hdl32", "vlp32", "vlp16", "os0-64", "mixed")  # lidar_models.LIDAR_MODELS + "mixed"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``indoor`` and ``outdoor`` sub-commands and their options to ``parser``."""
    kinds = parser.add_subparsers(dest="kind", required=True)
    outdoor = kinds.add_parser("outdoor", help="LiDAR sequences (streets, industrial sites), KITTI odometry layout")
    indoor = kinds.add_parser("indoor", help="depth-camera fragments of furnished rooms, 3DMatch layouts")
    for sub in (outdoor, indoor):
        sub.add_argument("--out", type=Path, required=True, help="output root folder (outside the repository)")
        sub.add_argument("--seed", type=int, default=0, help="random seed (same seed, same data)")
        sub.add_argument("--workers", type=int, default=1, help="parallel processes")
        sub.add_argument("--preview", type=Path, help="also write a top-view PNG of the first scan / fragment")
    outdoor.add_argument("--sequences", type=int, default=1, help="number of sequences")
    outdoor.add_argument("--scans", type=int, default=100, help="scans per sequence (10 Hz streets, 1 Hz walks)")
    outdoor.add_argument("--first-sequence", type=int, default=0, help="number of the first sequence's folder")
    outdoor.add_argument("--site", choices=("street", "industrial", "mixed"), default="street",
                         help="streets (driven) or indoor / industrial sites (walked, handheld)")
    outdoor.add_argument("--sensor", choices=SENSORS, default="hdl64", help="LiDAR model (beam layout, range, noise)")
    outdoor.add_argument("--azimuth-resolution", type=float, help="override the LiDAR's column spacing (degrees)")
    outdoor.add_argument("--max-range", type=float, help="override the LiDAR's maximum range (m)")
    indoor.add_argument("--scenes", type=int, default=1, help="number of rooms")
    indoor.add_argument("--fragments", type=int, default=8, help="fragments per room")
    indoor.add_argument("--layout", choices=("train", "test"), default="train",
                        help="train: FCGF npz + pair lists; test: ply fragments + 3DMatch and 3DLoMatch gt.log/gt.info")
    indoor.add_argument("--fusion", choices=("tsdf", "voxel"), default="tsdf",
                        help="tsdf: Kinect-like frames fused by TSDF (3DMatch); voxel: Gaussian noise, voxel average (fast)")
    indoor.add_argument("--frames", type=int, default=50, help="depth frames fused per fragment")
    indoor.add_argument("--yaw-per-fragment", type=float, default=25.0,
                        help="camera turn per fragment (degrees; smaller: more overlapping pairs)")
    indoor.add_argument("--stride", type=int, default=2, help="keep every stride-th pixel of the 640 x 480 camera")
    indoor.add_argument("--voxel-size", type=float, default=0.01, help="output voxel of the fragments (m)")


def _outdoor(args: argparse.Namespace) -> str:
    from dbenet_core.synthetic.parallel import synthesize_lidar

    overrides = {key: value for key, value in (("azimuth_resolution_deg", args.azimuth_resolution),
                                               ("max_range", args.max_range)) if value is not None}
    summaries = synthesize_lidar(args.out, args.sequences, seed=args.seed, workers=args.workers, scans=args.scans,
                                 site=args.site, sensor=args.sensor, first_sequence=args.first_sequence,
                                 preview=args.preview, progress=True, **overrides)
    points = sum(s.mean_points for s in summaries) / len(summaries)
    kinds = sorted({f"{s.settings['site']}/{s.settings['sensor']}" for s in summaries})
    return f"wrote {len(summaries)} sequences ({', '.join(kinds)}; {points:.0f} points per scan) to {args.out}"


def _indoor(args: argparse.Namespace) -> str:
    from dbenet_core.synthetic.parallel import synthesize_indoor

    summaries = synthesize_indoor(args.out, args.scenes, seed=args.seed, workers=args.workers, fragments=args.fragments,
                                  layout=args.layout, preview=args.preview, progress=True, fusion=args.fusion,
                                  frames_per_fragment=args.frames, stride=args.stride, voxel_size=args.voxel_size,
                                  yaw_per_fragment_deg=args.yaw_per_fragment)
    pairs = sum(s.pairs for s in summaries)
    points = sum(s.mean_points for s in summaries) / len(summaries)
    listed = "pairs with overlap >= 0.10" if args.layout == "train" else "3DMatch + 3DLoMatch pairs"
    return (f"wrote {len(summaries)} rooms x {args.fragments} fragments ({points:.0f} points each; {args.layout} "
            f"layout, {pairs} {listed}) to {args.out}")


def main(args: argparse.Namespace) -> int:
    """Generate and write the data set chosen by ``args``; prints a summary, returns the exit status."""
    start = time.perf_counter()
    try:
        summary = _outdoor(args) if args.kind == "outdoor" else _indoor(args)
    except (InputError, OSError) as error:  # OSError: the output folder cannot be written
        return report_input_error("dbenet synth", error)
    print(f"{summary} in {time.perf_counter() - start:.1f} s")
    return EXIT_OK


def run(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``) and run :func:`main`."""
    parser = argparse.ArgumentParser(prog="dbenet synth", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return main(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(run())
