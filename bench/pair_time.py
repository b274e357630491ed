"""Seconds per registration of the real 3DMatch pairs, end to end through ``register()``, with the
indoor preset as shipped (``dbenet``), with normals facing the frame origin instead of the estimated
viewpoint, and with FPFH, timed in one run (the reference: FPFH of the same run).

    .venv/bin/python bench/pair_time.py [--repeats 3] [--threads 2]

Prints the median total and the descriptor time (both clouds) over ``--repeats`` runs after one
warm-up registration (model load), and the ratio to FPFH. Figures in docs/BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dbenet_core.datasets.paths import shared_data_folder  # noqa: E402
from dbenet_core.descriptors import set_torch_threads  # noqa: E402
from dbenet_core.evaluation import yardstick  # noqa: E402
from dbenet_core.presets import preset  # noqa: E402
from dbenet_core.registration import register  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shared-data", type=Path, default=shared_data_folder())
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    set_torch_threads(args.threads)
    base = preset("indoor")
    configs = {"dbenet": base,
               "dbenet, viewpoint origin": base.replace(descriptor=dataclasses.replace(base.descriptor, viewpoint="origin")),
               "fpfh": base.replace(descriptor=dataclasses.replace(base.descriptor, name="fpfh"))}
    pairs = yardstick.load_pairs(args.shared_data, ("3dmatch",))
    register(pairs[0].source, pairs[0].target, base)
    print(f"| pair | descriptor | total s | descriptor s (both clouds) | total vs fpfh | accepted |\n|---|---|---|---|---|---|")
    for pair in pairs:
        medians = {}
        for label, config in configs.items():
            results = [register(pair.source, pair.target, config) for _ in range(args.repeats)]
            total = statistics.median(r.timings["total"] for r in results)
            features = statistics.median(r.timings["features_source"] + r.timings["features_target"] for r in results)
            medians[label] = (total, features, all(r.accepted for r in results))
        for label, (total, features, accepted) in medians.items():
            print(f"| {pair.name} | {label} | {total:.2f} | {features:.2f} | {total / medians['fpfh'][0]:.2f}x | {accepted} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
