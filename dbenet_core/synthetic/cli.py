"""``dbenet synth indoor|outdoor``: generate synthetic data sets on disk.

    dbenet synth outdoor --out DIR --scans 100 --seed 0 [--sequence 00]
    dbenet synth indoor --out DIR --scenes 2 --fragments 8 --seed 0 [--layout train|test]

Also runnable as ``python -m dbenet_core.synthetic.cli``. Exit status 0 on success, 2 on bad input.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Sequence

from dbenet_core.errors import InputError, report_input_error

EXIT_OK = 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``indoor`` and ``outdoor`` sub-commands and their options to ``parser``."""
    kinds = parser.add_subparsers(dest="kind", required=True)
    outdoor = kinds.add_parser("outdoor", help="street drive with a 64-beam LiDAR, KITTI odometry layout")
    indoor = kinds.add_parser("indoor", help="depth-camera fragments of furnished rooms, 3DMatch layouts")
    for sub in (outdoor, indoor):
        sub.add_argument("--out", type=Path, required=True, help="output root folder")
        sub.add_argument("--seed", type=int, default=0, help="random seed (same seed, same data)")
        sub.add_argument("--preview", type=Path, help="also write a top-view PNG of the first scan / fragment")
    outdoor.add_argument("--scans", type=int, default=100, help="number of scans (10 Hz)")
    outdoor.add_argument("--sequence", default="00", help="KITTI sequence name")
    outdoor.add_argument("--speed", type=float, default=10.0, help="mean vehicle speed (m/s)")
    outdoor.add_argument("--azimuth-resolution", type=float, default=0.18, help="LiDAR column spacing (degrees)")
    outdoor.add_argument("--max-range", type=float, default=100.0, help="LiDAR maximum range (m)")
    indoor.add_argument("--scenes", type=int, default=1, help="number of rooms")
    indoor.add_argument("--fragments", type=int, default=8, help="fragments per room")
    indoor.add_argument("--layout", choices=("train", "test"), default="train",
                        help="train: FCGF npz + pair lists; test: ply fragments + 3DMatch and 3DLoMatch gt.log/gt.info")
    indoor.add_argument("--frames", type=int, default=10, help="depth frames fused per fragment")
    indoor.add_argument("--stride", type=int, default=2, help="keep every stride-th pixel of the 640 x 480 camera")
    indoor.add_argument("--voxel-size", type=float, default=0.01, help="fusion voxel of the fragments (m)")


def _outdoor(args: argparse.Namespace) -> str:
    from dbenet_core.synthetic import generate_drive, write_kitti_sequence
    from dbenet_core.synthetic.preview import save_scan_preview
    from dbenet_core.synthetic.writers import check_kitti_destination

    check_kitti_destination(args.out, args.sequence)
    drive = generate_drive(args.scans, seed=args.seed, progress=True, speed=args.speed,
                           azimuth_resolution_deg=args.azimuth_resolution, max_range=args.max_range)
    sequence = write_kitti_sequence(drive, args.out, args.sequence)
    if args.preview:
        save_scan_preview(drive.scans[0], args.preview)
    points = sum(len(scan) for scan in drive.scans)
    return f"wrote {len(sequence)} scans ({points / len(sequence):.0f} points each) to {sequence.sequence_dir}"


def _indoor(args: argparse.Namespace) -> str:
    from dbenet_core.synthetic import generate_indoor_fragments, write_threedmatch_test, write_threedmatch_train
    from dbenet_core.synthetic.preview import save_fragment_preview

    fragments = generate_indoor_fragments(args.scenes, args.fragments, seed=args.seed, progress=True,
                                          frames_per_fragment=args.frames, stride=args.stride,
                                          voxel_size=args.voxel_size)
    if args.layout == "train":
        counts = f"{len(write_threedmatch_train(fragments, args.out))} pairs with overlap >= 0.10"
    else:
        counts = ", ".join(f"{benchmark}: {len(write_threedmatch_test(fragments, args.out, benchmark))} pairs"
                           for benchmark in ("3DMatch", "3DLoMatch"))
    if args.preview:
        save_fragment_preview(fragments[0], args.preview)
    return f"wrote {len(fragments)} fragments ({args.layout} layout, {counts}) to {args.out}"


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
