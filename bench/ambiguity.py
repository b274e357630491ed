"""What the ambiguity gate (``gates.max_ambiguity``) keeps and refuses, on the yardstick's pairs.

    .venv/bin/python bench/ambiguity.py [--groups hilti kitti] [--poses 10] [--thresholds 0.5 0.6 0.7]
        [--hilti-frames 0 20] [the other options of dbenet eval real's trials: --indoor-model M,
        --outdoor-model M, --descriptors dbenet fpfh, --seed S, --threads 1, --quiet, --shared-data D]

Registers every pair of the groups at its recorded pose and ``--poses`` random ones
(``yardstick.run_trials``) with the ambiguity measured but not applied, then prints per group and
descriptor the correct / wrong acceptances of the re-posed trials with no ambiguity gate and at
each threshold, and the largest ambiguity of a correct acceptance. ``--hilti-frames 0 20`` takes
the Hilti training split instead of the yardstick's keyframes 20-29 (docs/PRESETS.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dbenet_core import yardstick  # noqa: E402
from dbenet_core.datasets.paths import shared_data_folder  # noqa: E402

MEASURED_ONLY = 1e9
"""A finite ``max_ambiguity`` that no estimate reaches: the second search runs, the gate never refuses."""


def sweep_table(trials: list[yardstick.Trial], thresholds: list[float]) -> str:
    """Markdown: per group and descriptor, re-posed successes and 'right / wrong' acceptances."""
    header = " | ".join(f"<= {t}" for t in thresholds)
    lines = [f"| group | descriptor | success | no gate | {header} | max ambiguity of a right acceptance |",
             "|---|---|---|---|" + "---|" * len(thresholds) + "---|"]
    for group in dict.fromkeys(t.group for t in trials):
        for label in dict.fromkeys(t.descriptor for t in trials):
            moved = [t for t in trials if t.group == group and t.descriptor == label and t.pose > 0]
            if not moved:
                continue
            ambiguity = np.array([t.ambiguity for t in moved])
            accepted = np.array([t.accepted for t in moved])
            right = np.array([t.success for t in moved])
            cells = [f"{np.sum(keep & right)} / {np.sum(keep & ~right)}"
                     for keep in [accepted] + [accepted & (ambiguity <= t) for t in thresholds]]
            worst = f"{ambiguity[accepted & right].max():.3f}" if np.any(accepted & right) else "-"
            lines.append(f"| {group} | {label} | {right.sum()} of {len(moved)} | " + " | ".join(cells) + f" | {worst} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    yardstick.add_trial_arguments(parser)
    parser.set_defaults(shared_data=shared_data_folder(), groups=["hilti", "kitti"], threads=1)
    parser.add_argument("--thresholds", type=float, nargs="+", default=[0.5, 0.6, 0.7])
    parser.add_argument("--hilti-frames", type=int, nargs=2, metavar=("FIRST", "STOP"),
                        default=[yardstick.HILTI_TEST_FRAMES.start, yardstick.HILTI_TEST_FRAMES.stop])
    args = parser.parse_args()
    pairs, configs = yardstick.prepare(args, range(*args.hilti_frames))
    configs = {label: {setting: config.replace(gates=dataclasses.replace(config.gates, max_ambiguity=MEASURED_ONLY))
                       for setting, config in settings.items()} for label, settings in configs.items()}
    trials = yardstick.run_trials(pairs, configs, args.poses, args.seed, not args.quiet)
    print(f"correct / wrong acceptances of the re-posed trials ({args.poses} poses a pair), "
          f"Hilti keyframes {args.hilti_frames[0]}-{args.hilti_frames[1] - 1}")
    print(sweep_table(trials, args.thresholds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
