"""Benchmark: DBENet descriptor extraction (``extract_features``) on a real indoor and outdoor cloud.

Per configuration (each in its own process, so that its peak memory is its own): the median wall
time of ``extract_features`` and of its parts (voxelisation, KPConv pyramid incl. the neighbour
search, SFCN encoder, KPFCN, cross-attention, decoder), the peak resident memory the first
forward adds to the process, and the dense-GEMM FLOPs of the forward (every mm / bmm, counted by
``torch.utils.flop_counter``). The reference, timed in the same process, is one dense matmul with
the same FLOP count; "x ref" is each time divided by that matmul's time. Weights are freshly
initialised (the timing does not depend on their values).

    PYTHONPATH=. .venv/bin/python bench/model.py --threads 2 1 --output docs/benchmarks/model.md
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from dbenet_core.datasets.paths import shared_data_folder
from dbenet_core.kpconv.pyramid import build_pyramid
from dbenet_core.model import ModelConfig, build_model, prepare_batch
from dbenet_core.model.inference import extract_features
from dbenet_core.model.kpfcn import KPFCNInput
from dbenet_core.sparse import SparseTensor, quantize

DATA = shared_data_folder()
CASES = {
    "indoor": ("3dmatch/redkitchen_0_5/cloud_bin_0.npy", ModelConfig.indoor),
    "outdoor": ("kitti/seq00_000000_000001/000000.bin", ModelConfig.outdoor),
}
PARTS = ("voxelise", "KPConv pyramid + neighbours", "SFCN encoder", "KPFCN", "attention", "decoder")


def read_cloud(relative: str) -> np.ndarray:
    """The benchmark cloud [N, 3] float32 metres (.npy, or KITTI .bin float32 x, y, z, reflectance)."""
    path = DATA / relative
    if not path.is_file():
        sys.exit(f"benchmark data {path} not found (DBENET_SHARED_DATA, default ../shared/data from the repository root)")
    if path.suffix == ".bin":
        return np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3]
    return np.load(path).astype(np.float32)


def median_seconds(function: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``function`` over ``repeats`` calls."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def part_functions(model, cloud: np.ndarray) -> dict[str, Callable[[], object]]:
    """One callable per part of the forward, each fed with the previous parts' outputs."""
    config = model.config
    points = cloud.astype(np.float64)
    batch = prepare_batch([cloud], config)
    with torch.no_grad():
        skips = model.encode(SparseTensor(batch.coords, torch.ones(len(batch.coords), 1)))
        context = model.kpfcn(batch.kpfcn)
        fused = skips.s8.replace(model.attend(skips.s8, context, batch.kpfcn.lengths[-1]))

    def pyramid():
        return KPFCNInput.from_pyramid(
            build_pyramid([points], config.kp_first_subsampling_dl, config.neighbor_limits, config.kp_conv_radius)
        )

    return {
        "voxelise": lambda: quantize(points, config.voxel_size),
        "KPConv pyramid + neighbours": pyramid,
        "SFCN encoder": lambda: model.encode(SparseTensor(batch.coords, torch.ones(len(batch.coords), 1))),
        "KPFCN": lambda: model.kpfcn(batch.kpfcn),
        "attention": lambda: model.attend(skips.s8, context, batch.kpfcn.lengths[-1]),
        "decoder": lambda: torch.nn.functional.normalize(model.decode(fused, skips), dim=1),
    }


def measure(case: str, repeats: int) -> dict:
    """Timings, memory and FLOPs of one configuration (run inside its own process)."""
    relative, make_config = CASES[case]
    cloud = read_cloud(relative)
    torch.manual_seed(0)
    model = build_model(make_config()).eval()
    baseline_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    keypoints, _ = extract_features(model, cloud)
    peak_mib = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - baseline_kib) / 1024
    batch = prepare_batch([cloud], model.config)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(batch)
    flops = counter.get_total_flops()
    side = max(1, round((flops / 2) ** (1 / 3)))
    a, b = torch.randn(side, side), torch.randn(side, side)
    reference = median_seconds(lambda: a @ b, repeats)
    with torch.no_grad():
        parts = {name: median_seconds(fn, repeats) for name, fn in part_functions(model, cloud).items()}
    total = median_seconds(lambda: extract_features(model, cloud), repeats)
    return {"case": case, "threads": torch.get_num_threads(), "points": len(cloud), "voxels": len(keypoints), "stride8": int(batch.kpfcn.lengths[-1][0]),
            "kpfcn_points": [int(x[0]) for x in batch.kpfcn.lengths], "gflop": flops / 1e9,
            "reference_s": reference, "reference_side": side, "total_s": total, "parts_s": parts, "peak_mib": peak_mib}


def table(results: list[dict], repeats: int) -> str:
    lines = [
        "# Model benchmark: `extract_features` (DBENet, random weights)",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores shared with other work, no GPU, "
        f"torch {torch.__version__}; medians of {repeats} runs; each column in its own process.",
        "",
        "    PYTHONPATH=. .venv/bin/python bench/model.py --threads 2 1 --output docs/benchmarks/model.md",
        "",
        "Reference: one dense float32 matmul with the forward's dense-GEMM FLOP count (every mm / bmm of",
        "the forward, counted by `torch.utils.flop_counter`), timed in the same process; `x ref` = time /",
        "reference time. Peak memory: resident-set growth of the process during the first forward.",
        "",
        "| | " + " | ".join(f"{r['case']}, {r['threads']} thread{'s' * (r['threads'] > 1)}" for r in results) + " |",
        "|---|" + "---|" * len(results),
    ]

    def row(label: str, cells: list[str]) -> None:
        lines.append(f"| {label} | " + " | ".join(cells) + " |")

    row("input points", [f"{r['points']:,}" for r in results])
    row("voxels (descriptors)", [f"{r['voxels']:,}" for r in results])
    row("KPFCN points per layer", [" / ".join(f"{n:,}" for n in r["kpfcn_points"]) for r in results])
    row("forward GEMM GFLOP", [f"{r['gflop']:.2f}" for r in results])
    row("reference matmul", [f"{r['reference_s'] * 1e3:.0f} ms ({r['reference_side']}^3)" for r in results])
    row("**extract_features**", [f"**{r['total_s']:.2f} s ({r['total_s'] / r['reference_s']:.1f} x ref)**"
                                 for r in results])
    for part in PARTS:
        row(part, [f"{r['parts_s'][part]:.3f} s ({r['parts_s'][part] / r['reference_s']:.1f} x ref)" for r in results])
    row("peak memory of a forward", [f"{r['peak_mib']:.0f} MiB" for r in results])
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[2], help="intra-op thread counts to measure")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--output", type=Path, help="write the Markdown table here")
    parser.add_argument("--case", choices=sorted(CASES), help="measure one configuration, print JSON (internal)")
    args = parser.parse_args()
    if args.case:
        torch.set_num_threads(args.threads[0])
        print(json.dumps(measure(args.case, args.repeats)))
        return
    results = []
    for threads in args.threads:
        for case in CASES:
            command = [sys.executable, __file__, "--case", case, "--threads", str(threads), "--repeats", str(args.repeats)]
            output = subprocess.run(command, check=True, capture_output=True, text=True).stdout
            results.append(json.loads(output.strip().splitlines()[-1]))
    text = table(results, args.repeats)
    print(text)
    if args.output:
        args.output.write_text(text)


if __name__ == "__main__":
    main()
