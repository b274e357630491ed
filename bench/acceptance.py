"""What the acceptance gates keep and refuse on the yardstick's pairs, over a grid of their values.

    .venv/bin/python bench/acceptance.py [--groups hilti hilti_wide kitti] [--poses 10]
        [--min-inliers-with-overlap 6 8 10] [--min-overlap 0.3] [--max-ambiguity 0.8 0.85 0.9]
        [--hilti-frames 0 20] [the other options of dbenet eval real's trials: --indoor-model M,
        --outdoor-model M, --descriptors dbenet fpfh, --seed S, --threads 1, --quiet, --shared-data D]

Registers every pair of the groups at its recorded pose and ``--poses`` random ones
(``yardstick.run_trials``) with the support and ambiguity gates measured but not applied (the
stronger mode is still chosen, as the pipeline does), then judges each trial's evidence again with
:func:`dbenet_core.gates.check_gates` at every combination of the values given, and prints per
group and descriptor the right / wrong acceptances over all its trials. ``--hilti-frames 0 20``
takes the Hilti training split instead of the yardstick's keyframes 20-29: the presets' values are
chosen there and checked on the yardstick (docs/PRESETS.md). ``--out F.json`` keeps the trials.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dbenet_core.config import RegistrationConfig  # noqa: E402
from dbenet_core.datasets.paths import shared_data_folder  # noqa: E402
from dbenet_core.evaluation import yardstick  # noqa: E402
from dbenet_core.evaluation.cli import add_trial_arguments, prepare  # noqa: E402
from dbenet_core.gates import Evidence, check_gates  # noqa: E402

MEASURED_ONLY = 1e9
"""A finite ``max_ambiguity`` that no estimate reaches: the second search runs, the gate never refuses."""


def measured_only(config: RegistrationConfig) -> RegistrationConfig:
    """``config`` with the support and ambiguity gates open (their evidence still measured)."""
    gates = dataclasses.replace(config.gates, min_inliers_with_overlap=0, min_overlap=0.0, min_overlap_points=0,
                                max_ambiguity=MEASURED_ONLY)
    return config.replace(gates=gates)


def accepted_at(trial: yardstick.Trial, config: RegistrationConfig) -> bool:
    """Whether ``config``'s gates accept the trial: its measured-only run passed every other gate
    and its evidence passes :func:`check_gates` (no prior, so no jump gates)."""
    if trial.reason is not None:
        return False
    evidence = Evidence(np.eye(4), trial.num_inliers, trial.overlap, trial.overlap_points, 0.0, trial.ambiguity)
    return check_gates(evidence, None, config) is None


def sweep_table(trials: list[yardstick.Trial], configs: dict[str, dict[str, RegistrationConfig]],
                grid: list[tuple[int, float, float]]) -> str:
    """Markdown: per group and descriptor, successes and 'right / wrong' acceptances at each grid
    point ``(min_inliers_with_overlap, min_overlap, max_ambiguity)``."""
    header = " | ".join(f"{count} / {overlap} / {ambiguity}" for count, overlap, ambiguity in grid)
    lines = [f"| group | descriptor | success | {header} |", "|---|---|---|" + "---|" * len(grid)]
    for group in dict.fromkeys(t.group for t in trials):
        for label in dict.fromkeys(t.descriptor for t in trials):
            rows = [t for t in trials if t.group == group and t.descriptor == label]
            if not rows:
                continue
            base = configs[label][yardstick.GROUP_SETTING[group]]
            cells = []
            for count, overlap, ambiguity in grid:
                config = base.replace(gates=dataclasses.replace(base.gates, min_inliers_with_overlap=count,
                                                                min_overlap=overlap, max_ambiguity=ambiguity))
                kept = [accepted_at(t, config) for t in rows]
                cells.append(f"{sum(k and t.success for k, t in zip(kept, rows))} / "
                             f"{sum(k and not t.success for k, t in zip(kept, rows))}")
            lines.append(f"| {group} | {label} | {sum(t.success for t in rows)} of {len(rows)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_trial_arguments(parser)
    parser.set_defaults(shared_data=shared_data_folder(), groups=["hilti", "hilti_wide", "kitti"], threads=1)
    parser.add_argument("--min-inliers-with-overlap", type=int, nargs="+", default=[6, 8, 10, 30])
    parser.add_argument("--min-overlap", type=float, nargs="+", default=[0.3])
    parser.add_argument("--max-ambiguity", type=float, nargs="+", default=[0.8, 0.85, 0.9])
    parser.add_argument("--hilti-frames", type=int, nargs=2, metavar=("FIRST", "STOP"),
                        default=[yardstick.HILTI_TEST_FRAMES.start, yardstick.HILTI_TEST_FRAMES.stop])
    parser.add_argument("--out", type=Path, help="write the trials here (JSON)")
    args = parser.parse_args()
    pairs, configs = prepare(args, range(*args.hilti_frames))
    measuring = {label: {setting: measured_only(config) for setting, config in settings.items()}
                 for label, settings in configs.items()}
    trials = yardstick.run_trials(pairs, measuring, args.poses, args.seed, not args.quiet)
    if args.out is not None:
        args.out.write_text(json.dumps([dataclasses.asdict(t) for t in trials], indent=1))
    grid = list(itertools.product(args.min_inliers_with_overlap, args.min_overlap, args.max_ambiguity))
    print(f"right / wrong acceptances of every trial ({args.poses} random poses a pair and the recorded one), "
          f"Hilti keyframes {args.hilti_frames[0]}-{args.hilti_frames[1] - 1}; columns: "
          "min_inliers_with_overlap / min_overlap / max_ambiguity")
    print(sweep_table(trials, configs, grid))
    return 0


if __name__ == "__main__":
    sys.exit(main())
