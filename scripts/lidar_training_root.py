"""Build the LiDAR training and validation roots (KITTI layout) of the shipped `outdoor` model.

    python scripts/lidar_training_root.py --synthetic DATA/outdoor --hilti ../shared/data/train/hilti_os0 \
        --out DATA/mix --val-out DATA/hilti_val --real-copies 8

The training root links every synthetic sequence of ``--synthetic`` (``dbenet synth outdoor``) and
``--real-copies`` copies of the Hilti OS0 keyframes 0-19 (real scans; the copies weigh the real
pairs against the synthetic ones: each copy is sampled with its own crops and rotations). The
validation root holds keyframes 20-29, the ones the real-data yardstick (``dbenet eval real``)
uses, so that training never sees them. Files are symbolic links; nothing is copied.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HILTI_TRAIN_FRAMES = range(0, 20)
HILTI_VALIDATION_FRAMES = range(20, 30)
FIRST_REAL_SEQUENCE = 50


def link_frames(hilti: Path, root: Path, sequence: str, frames: range) -> None:
    """``root/sequences/<sequence>`` (+ ``root/poses/<sequence>.txt``) holding ``frames`` of ``hilti``."""
    folder = root / "sequences" / sequence
    (folder / "velodyne").mkdir(parents=True)
    (root / "poses").mkdir(exist_ok=True)
    (folder / "calib.txt").symlink_to((hilti / "calib.txt").resolve())
    for new, old in enumerate(frames):
        (folder / "velodyne" / f"{new:06d}.bin").symlink_to((hilti / "velodyne" / f"{old:06d}.bin").resolve())
    times = (hilti / "times.txt").read_text().splitlines()
    poses = (hilti / "poses.txt").read_text().splitlines()
    (folder / "times.txt").write_text("\n".join(times[i] for i in frames) + "\n")
    (root / "poses" / f"{sequence}.txt").write_text("\n".join(poses[i] for i in frames) + "\n")


def build(synthetic: Path | None, hilti: Path, out: Path, val_out: Path, real_copies: int) -> None:
    """Write the training root ``out`` and the validation root ``val_out`` (both must not exist)."""
    for root in (out, val_out):
        if root.exists():
            raise SystemExit(f"{root} exists; choose a new folder")
    (out / "sequences").mkdir(parents=True)
    (out / "poses").mkdir()
    if synthetic is not None:
        for sequence in sorted(path for path in (synthetic / "sequences").iterdir() if path.is_dir()):
            (out / "sequences" / sequence.name).symlink_to(sequence.resolve())
            (out / "poses" / f"{sequence.name}.txt").symlink_to((synthetic / "poses" / f"{sequence.name}.txt").resolve())
    for copy in range(real_copies):
        link_frames(hilti, out, f"{FIRST_REAL_SEQUENCE + copy:02d}", HILTI_TRAIN_FRAMES)
    link_frames(hilti, val_out, f"{FIRST_REAL_SEQUENCE:02d}", HILTI_VALIDATION_FRAMES)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--synthetic", type=Path, help="a `dbenet synth outdoor` root (sequences/, poses/)")
    parser.add_argument("--hilti", type=Path, required=True, help="../shared/data/train/hilti_os0")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--val-out", type=Path, required=True)
    parser.add_argument("--real-copies", type=int, default=8)
    args = parser.parse_args(argv)
    build(args.synthetic, args.hilti, args.out, args.val_out, args.real_copies)
    return 0


if __name__ == "__main__":
    sys.exit(main())
