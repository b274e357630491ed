"""Seconds per registration of real pairs, end to end through ``register()``: the 3DMatch pairs
(indoor preset), the KITTI 00 pair and a Hilti keyframe pair (outdoor preset), each with the
shipped ``dbenet`` descriptor and with FPFH in the same run (the reference), on an idle machine
and, with ``--busy-core``, again while another process keeps one core busy (a Python busy loop,
as ``bench/threads.py``).

    .venv/bin/python bench/pair_time.py [--repeats 3] [--threads 2] [--busy-core] [--out FILE.md]

Prints the median total, the median descriptor time of one cloud and the ratio to FPFH over
``--repeats`` runs after one warm-up registration per preset (model load), and with
``--busy-core`` the busy totals and their ratio to the idle ones. Figures in docs/BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from bench.threads import busy_core, emit  # noqa: E402
from dbenet_core.datasets.paths import shared_data_folder  # noqa: E402
from dbenet_core.descriptors import set_torch_threads  # noqa: E402
from dbenet_core.evaluation import yardstick  # noqa: E402
from dbenet_core.presets import preset  # noqa: E402
from dbenet_core.registration import register  # noqa: E402

DESCRIPTORS = ("dbenet", "fpfh")


@dataclasses.dataclass(frozen=True)
class TimedPair:
    """A real pair in its own frames (``source``, ``target`` ``[N, 3]`` metres) and the preset it runs with."""

    label: str
    setting: str
    source: np.ndarray
    target: np.ndarray


def lidar_and_indoor_pairs(shared_data: Path) -> dict[str, TimedPair]:
    """The timed pairs by short name: the yardstick's two 3DMatch pairs, its KITTI 00 pair and its
    first Hilti keyframe pair (:func:`dbenet_core.evaluation.yardstick.load_pairs`)."""
    names = {"geotransformer_demo": "3DMatch demo", "redkitchen_0_5": "3DMatch redkitchen"}
    pairs: dict[str, TimedPair] = {}
    for pair in yardstick.load_pairs(shared_data, ("3dmatch", "kitti", "hilti")):
        name = names.get(pair.name, pair.group.upper() if pair.group == "kitti" else pair.group.capitalize())
        if name not in pairs:
            pairs[name] = TimedPair(pair.name, yardstick.GROUP_SETTING[pair.group], pair.source, pair.target)
    return pairs


def descriptor_config(setting: str, descriptor: str):
    """The preset ``setting`` with the descriptor ``descriptor``."""
    base = preset(setting)
    return base.replace(descriptor=dataclasses.replace(base.descriptor, name=descriptor))


def time_pairs(pairs: dict[str, TimedPair], repeats: int) -> dict[tuple[str, str], tuple[float, float, bool]]:
    """Median total seconds, median seconds of one cloud's features and whether every run was
    accepted, per (pair, descriptor)."""
    medians = {}
    for name, pair in pairs.items():
        for descriptor in DESCRIPTORS:
            config = descriptor_config(pair.setting, descriptor)
            results = [register(pair.source, pair.target, config) for _ in range(repeats)]
            medians[name, descriptor] = (
                statistics.median(r.timings["total"] for r in results),
                statistics.median(r.timings[key] for r in results for key in ("features_source", "features_target")),
                all(r.accepted for r in results),
            )
    return medians


def table(idle: dict, busy: dict | None) -> str:
    """Markdown rows of the idle figures, with the busy ones and their ratios when measured."""
    header = ["pair", "descriptor", "total s", "one cloud's features s", "total vs fpfh", "accepted"]
    if busy is not None:
        header += ["busy: total s", "busy: features s", "busy / idle total", "busy / idle features", "busy vs fpfh"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for (name, descriptor), (total, features, accepted) in idle.items():
        row = [name, descriptor, f"{total:.2f}", f"{features:.3f}", f"{total / idle[name, 'fpfh'][0]:.2f}x", str(accepted)]
        if busy is not None:
            busy_total, busy_features, _ = busy[name, descriptor]
            row += [f"{busy_total:.2f}", f"{busy_features:.3f}", f"{busy_total / total:.2f}x",
                    f"{busy_features / features:.2f}x", f"{busy_total / busy[name, 'fpfh'][0]:.2f}x"]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shared-data", type=Path, default=shared_data_folder())
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--busy-core", action="store_true", help="also time every case with one core kept busy")
    parser.add_argument("--out", type=Path, help="also write the table to this Markdown file")
    args = parser.parse_args()
    set_torch_threads(args.threads)
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    load = os.getloadavg()[0]
    pairs = lidar_and_indoor_pairs(args.shared_data)
    for setting in {pair.setting for pair in pairs.values()}:  # model load and first-call costs
        first = next(pair for pair in pairs.values() if pair.setting == setting)
        register(first.source, first.target, preset(setting))
    idle = time_pairs(pairs, args.repeats)
    busy = None
    if args.busy_core:
        with busy_core():
            busy = time_pairs(pairs, args.repeats)
    text = (f"Command: `.venv/bin/python bench/pair_time.py --repeats {args.repeats} --threads {args.threads}"
            f"{' --busy-core' if args.busy_core else ''}` ({started}, {os.cpu_count()} cores shared with other work, "
            f"load average {load:.1f} before the run, {os.getloadavg()[0]:.1f} after; OMP_WAIT_POLICY "
            f"{os.environ.get('OMP_WAIT_POLICY', 'unset')})\n\n" + table(idle, busy) + "\n")
    emit(text, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
