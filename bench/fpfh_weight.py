"""Choose a model's FPFH weight (``ModelConfig.fpfh_weight``) on training data, never on the yardstick.

    .venv/bin/python bench/fpfh_weight.py [--model outdoor] [--weights 0 0.5 0.7 0.8 0.9 0.95] [--poses 1]
    .venv/bin/python bench/fpfh_weight.py --rooms ROOMS --model RUN/model [--weights 0.8 0.9 0.95 0.99]

With ``--rooms`` (an FCGF 3DMatch training layout, e.g. synthetic rooms kept out of the model's
training) the pairs are those rooms' overlapping fragments, registered with the indoor preset at the
recorded pose and ``--poses`` random rotations (any axis) instead.

Registers the pairs of the Hilti keyframes 0-19 (the training split of ../shared/data/train/hilti_os0;
1, 2 and 4 keyframes apart, as the yardstick pairs 20-29) with the outdoor preset and the model fused
at each weight, plus FPFH, at the recorded pose and ``--poses`` random yaws, and prints the
yardstick's table (success, acceptance, inlier ratio). Pick the weight with the best inlier ratio;
the yardstick (``dbenet eval real``) then measures the model on data it never saw. The figures behind
the shipped outdoor weight are in docs/MODELS.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dbenet_core.datasets.paths import shared_data_folder  # noqa: E402
from dbenet_core.descriptors import set_torch_threads  # noqa: E402
from dbenet_core.evaluation import yardstick  # noqa: E402
from dbenet_core.presets import preset  # noqa: E402

TRAINING_FRAMES = range(0, 20)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shared-data", type=Path, default=shared_data_folder())
    parser.add_argument("--model", default="outdoor", help="shipped name or checkpoint path")
    parser.add_argument("--weights", type=float, nargs="+", default=[0.0, 0.5, 0.7, 0.8, 0.9, 0.95])
    parser.add_argument("--poses", type=int, default=1, help="random yaws per pair besides the recorded pose")
    parser.add_argument("--rooms", type=Path, help="indoor: synthetic rooms (3DMatch training layout) instead of Hilti")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    set_torch_threads(args.threads)
    setting = "indoor" if args.rooms else "outdoor"
    base = preset(setting)
    configs = {f"w={weight}": {setting: base.replace(descriptor=dataclasses.replace(
        base.descriptor, model=args.model, fpfh_weight=weight, threads=args.threads))} for weight in args.weights}
    configs["fpfh"] = {setting: base.replace(descriptor=dataclasses.replace(base.descriptor, name="fpfh", threads=args.threads))}
    if args.rooms:
        pairs = yardstick.room_pairs(args.rooms)
        where = f"the rooms under {args.rooms}"
    else:
        pairs = yardstick.load_pairs(args.shared_data, ("hilti",), hilti_frames=TRAINING_FRAMES)
        where = f"the Hilti keyframes {TRAINING_FRAMES.start}-{TRAINING_FRAMES.stop - 1}"
    trials = yardstick.run_trials(pairs, configs, args.poses)
    print(f"{len(pairs)} pairs of {where}, model {args.model}")
    print(yardstick.render_markdown(yardstick.summarise(trials)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
