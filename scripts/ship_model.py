"""Ship a trained checkpoint as a built-in model: fp16 ``dbenet_core/model/weights/<name>.safetensors`` + JSON.

    .venv/bin/python scripts/ship_model.py RUN/checkpoint.safetensors outdoor \
        --from-model dbenet_core/model/weights/outdoor.safetensors --data DATA/mix --note "fine-tuned ..."

The JSON's provenance records the previous model and the training data by name and SHA-256
(``dbenet_core.training.provenance``), the checkpoint's own training record (step, options) without
paths, and the note. Ship only weights that the real-data yardstick (``dbenet eval real``) shows better.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from dbenet_core.checkpoints import WEIGHTS_DIR, load_model, save_checkpoint
from dbenet_core.training.provenance import fingerprint


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("name", choices=("indoor", "outdoor"))
    parser.add_argument("--from-model", type=Path, help="the model the run started from")
    parser.add_argument("--data", type=Path, action="append", default=[], help="training data root (repeatable)")
    parser.add_argument("--note", default="")
    parser.add_argument("--fpfh-weight", type=float,
                        help="the shipped descriptor's FPFH share (default: the checkpoint's), chosen by measurement")
    args = parser.parse_args(argv)
    record = json.loads(args.checkpoint.with_suffix(".json").read_text()).get("provenance", {})
    training = {key: value for key, value in record.get("training", {}).items()
                if not isinstance(value, str) or "/" not in value}
    provenance = {"step": record.get("step"), "training": training, "note": args.note,
                  "data": [fingerprint(root) for root in args.data],
                  "started_from": fingerprint(args.from_model) if args.from_model else None}
    if "fpfh_head" in record:
        provenance["fpfh_head"] = record["fpfh_head"]
    model = load_model(str(args.checkpoint))
    if args.fpfh_weight is not None:
        model.config = dataclasses.replace(model.config, fpfh_weight=args.fpfh_weight)
    weights, _ = save_checkpoint(model, WEIGHTS_DIR / args.name, provenance=provenance, fp16=True)
    print(f"wrote {weights} ({weights.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
