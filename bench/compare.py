"""dbenet side by side with its peers on 2 CPU cores: time and accuracy on the shared real pairs
and on a synthetic drive, and the outdoor pipeline's latency / peak memory against input size.

Methods, all timed in this one process (torch, small_gicp and KISS-ICP limited to ``--threads``;
Open3D and scipy's k-d tree use every core, two on the reference machine):

- ``dbenet``: the shipped models (``DescriptorConfig(name="dbenet", model="indoor" / "outdoor")``)
  through :func:`dbenet_core.registration.register` (pairs) and :class:`Odometry` (drive), with
  the stages of ``result.timings`` and the network's parts (SFCN encoder, KPFCN, attention,
  decoder; timed by forward hooks on the model's top-level modules).
- ``fpfh``: Open3D FPFH through the same ``register`` / ``Odometry`` and RANSAC settings.
- ``small_gicp``: GICP from the identity and from a guess 30 degrees off the truth (about z, and
  about a random axis indoors; rotated about the source centroid), scan-to-scan on the drive.
- ``kiss_icp``: KISS-ICP odometry over the drive (scan-to-map, deskew off: the synthetic scans
  have no motion distortion).
- ``identity``: no registration at all, the floor that a success criterion must beat.

Ratios are computed pair by pair (frame by frame on the drive), ``time_peer / time_dbenet``, then
the median: below 1 the peer is faster. When the dbenet weights are missing, dbenet is reported
as not available and FPFH is the reference (per section: real pairs, drive).

    .venv/bin/python bench/compare.py --scans 100 --threads 2

small_gicp is a dependency (tracking); KISS-ICP is benchmark-only (``pip install kiss-icp``).
The cases live in compare_cases.py, the peers' adapters in compare_peers.py, the shared pieces in
compare_common.py and the report rendering in compare_report.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dbenet_core.synthetic import generate_drive
from compare_cases import (
    load_descriptors,
    median_ratios,
    run_drive,
    run_pairs,
    run_replay,
    run_scaling,
    scaling_case,
    trajectory_summary,
)
from compare_common import DATA, PEERS, ROOT, peer_versions, require_peer
from compare_report import markdown, plot_scaling


def machine(threads: int) -> dict[str, Any]:
    """What the benchmark ran on."""
    return {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "threads": threads,
            "python": platform.python_version(), "gpu": "none"}


def run(args: argparse.Namespace) -> dict[str, Any]:
    """The whole comparison; returns the JSON-safe report."""
    started, wall = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), time.perf_counter()
    for peer in PEERS:
        require_peer(peer)
    models = {"indoor": args.indoor_model, "outdoor": args.outdoor_model}
    descriptors = load_descriptors(models)
    pair_reference, drive_reference = descriptors.reference(("indoor", "outdoor")), descriptors.reference(("outdoor",))
    pair_outcomes = run_pairs(descriptors, args.repeats, args.threads, args.seed, args.ransac_seeds)
    drive = generate_drive(num_scans=args.scans, seed=args.seed, progress=True)
    trajectories, truth = run_drive(descriptors, drive, args.threads)
    replays = run_replay(descriptors, drive)
    frames = [frame for trajectory in trajectories for frame in trajectory.frames]
    reference_frames = next(t.frames for t in trajectories if t.method == drive_reference)
    drive_stages = {key: float(np.median([frame.stages[key] for frame in reference_frames]))
                    for key in reference_frames[0].stages}
    scaling_methods = [method for method, configs in descriptors.configs.items() if "outdoor" in configs]
    scaling_methods.append("small_gicp")
    scaling = run_scaling(scaling_methods, args.outdoor_model, args.threads, args.seed)
    return {
        "command": args.command, "started": started, "machine": machine(args.threads), "versions": peer_versions(),
        "pair_reference": pair_reference, "drive_reference": drive_reference,
        "dbenet_missing": descriptors.dbenet_missing, "repeats": args.repeats,
        "scans": args.scans, "seed": args.seed,
        "pair_outcomes": [dataclasses.asdict(item) for item in pair_outcomes],
        "pair_ratios": median_ratios(pair_outcomes, pair_reference),
        "drive_summaries": {t.method: trajectory_summary(t, truth) for t in trajectories},
        "drive_ratios": median_ratios(frames, drive_reference), "drive_reference_stages": drive_stages,
        "drive_frames": [dataclasses.asdict(frame) for frame in frames], "replay": replays,
        "ransac_seeds": args.ransac_seeds,
        "scaling": scaling, "plot": os.path.relpath(args.plot, args.markdown.parent), "models": models,
        "wall_s": time.perf_counter() - wall,
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=100, help="scans of the synthetic drive (at least 2)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per real pair (medians)")
    parser.add_argument("--threads", type=int, default=2, help="threads of every method")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ransac-seeds", type=int, default=5,
                        help="keypoint-sampling / RANSAC seeds whose successes are counted on the real pairs")
    parser.add_argument("--baseline", type=Path, default=ROOT / "docs" / "benchmarks" / "compare_baseline.json",
                        help="an earlier run's JSON report, shown before / after this one (skipped when missing)")
    parser.add_argument("--indoor-model", default="indoor", help="shipped model name or checkpoint path")
    parser.add_argument("--outdoor-model", default="outdoor", help="shipped model name or checkpoint path")
    parser.add_argument("--markdown", type=Path, default=ROOT / "docs" / "benchmarks" / "compare.md")
    parser.add_argument("--plot", type=Path, default=ROOT / "docs" / "images" / "compare_scaling.png")
    parser.add_argument("--scaling-case", nargs=2, metavar=("METHOD", "FRACTION"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.scans < 2 or args.repeats < 1 or args.threads < 1 or args.ransac_seeds < 1:
        parser.error("need --scans >= 2, --repeats >= 1, --threads >= 1 and --ransac-seeds >= 1")
    args.command = ".venv/bin/python bench/compare.py " + " ".join(sys.argv[1:] if argv is None else argv)
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.scaling_case:
        method, fraction = args.scaling_case
        print(json.dumps(scaling_case(method, float(fraction), args.outdoor_model, args.threads, args.seed)))
        return
    if not DATA.is_dir():
        raise SystemExit(f"the shared real data is not at {DATA} (see ../shared/data/README.md)")
    report = run(args)
    plot_scaling(report["scaling"], args.plot)
    args.markdown.parent.mkdir(parents=True, exist_ok=True)
    args.markdown.with_suffix(".json").write_text(json.dumps(report, indent=1) + "\n")
    baseline = json.loads(args.baseline.read_text()) if args.baseline.is_file() else None
    text = markdown(report, baseline)
    args.markdown.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
