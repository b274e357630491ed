"""Print the figures that test/test_shipped_weights.py checks, for the shipped weights or others.

    .venv/bin/python scripts/measure_shipped_weights.py                 # the shipped indoor / outdoor
    .venv/bin/python scripts/measure_shipped_weights.py --untrained     # random-init nets of the same shape
    DBENET_TEST_MODEL_OUTDOOR=run/outdoor.safetensors .venv/bin/python scripts/measure_shipped_weights.py

``--fused`` adds one row per pair for the descriptor as shipped (the network fused with FPFH by the
model's own weight; the rows without it are the network alone). Prints one row per pair (inlier ratio of RANSAC's correspondences, rotation / translation error of
the RANSAC estimate, inliers) and the floors / ceilings that the measured values would suggest
(``--margin``), to copy into the constants at the top of test/test_shipped_weights.py.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))

from shipped_weights_pairs import PAIRS, FeatureCache, measure  # noqa: E402

from dbenet_core.datasets.paths import shared_data_folder


def write_untrained(folder: Path) -> None:
    """Random-init networks of the shipped models' configurations, exported through the test variables."""
    import torch

    from dbenet_core.checkpoints import WEIGHTS_DIR, _read_metadata, save_checkpoint
    from dbenet_core.model.config import ModelConfig
    from dbenet_core.model.dbenet import build_model

    torch.manual_seed(0)
    for name in ("indoor", "outdoor"):
        model = build_model(ModelConfig.from_dict(_read_metadata(WEIGHTS_DIR / f"{name}.json")["config"]))
        weights, _ = save_checkpoint(model, folder / f"untrained_{name}", provenance={"note": "random init"})
        os.environ[f"DBENET_TEST_MODEL_{name.upper()}"] = str(weights)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shared-data", type=Path, default=shared_data_folder())
    parser.add_argument("--untrained", action="store_true", help="measure random-init networks of the same shape")
    parser.add_argument("--fused", action="store_true",
                        help="also measure each model's descriptor as shipped (fused with FPFH by its own weight)")
    parser.add_argument("--margin", type=float, default=2.0, help="factor for the suggested floors / ceilings")
    args = parser.parse_args()
    from dbenet_core.descriptors import set_torch_threads

    set_torch_threads(1)  # as the test (conftest's one_torch_thread)
    with tempfile.TemporaryDirectory() as folder:
        if args.untrained:
            write_untrained(Path(folder))
        cache = FeatureCache(args.shared_data)
        print(f"{'pair':22s} {'model':18s} {'IR':>7s} {'RE deg':>8s} {'TE m':>8s} {'inliers':>8s}  accepted  "
              f"| suggested IR floor, RE / TE ceilings (margin {args.margin})")
        for pair, fused in [(pair, False) for pair in PAIRS] + [(pair, True) for pair in PAIRS if args.fused]:
            began = time.perf_counter()
            figures = measure(pair, cache, fused)
            label = Path(figures.model).stem + (" fused" if fused else "")
            print(f"{figures.name:22s} {label:18s} {figures.inlier_ratio:7.4f} "
                  f"{figures.rotation_error_deg:8.3f} {figures.translation_error_m:8.4f} {figures.num_inliers:8d}  "
                  f"{str(figures.accepted):8s}  | {figures.inlier_ratio / args.margin:.4f}, "
                  f"{figures.rotation_error_deg * args.margin:.2f} deg, {figures.translation_error_m * args.margin:.3f} m"
                  f"  ({time.perf_counter() - began:.1f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
