"""Profile of the KPConv branch: pyramid (subsampling + neighbours) and KPFCN forward, per phase.

For the shipped indoor / outdoor models on the benchmark clouds of bench/model.py, at each
requested torch thread count: median wall times of ``build_pyramid`` (with the torch conversion),
of the influences of a forward, of every encoder block (its influences precomputed), and of the
whole KPFCN forward (inference, no gradients), each also as a ratio to one dense float32 matmul
with the forward's GEMM FLOP count timed in the same process. ``--table`` adds torch.profiler's
operator table of one forward.

    PYTHONPATH=. .venv/bin/python bench/kpfcn_profile.py --threads 1 2
"""

from __future__ import annotations

import argparse

import torch
from torch.utils.flop_counter import FlopCounterMode

from bench.model import CASES, median_seconds, read_cloud
from dbenet_core.descriptors import cached_model
from dbenet_core.kpconv.blocks import Neighborhood
from dbenet_core.kpconv.pyramid import build_pyramid
from dbenet_core.model.kpfcn import KPFCN, KPFCNInput


def hoods(inputs: KPFCNInput) -> tuple[list[Neighborhood], list[Neighborhood]]:
    """Fresh convolution and pooling neighbourhoods of each layer, as KPFCN.forward builds them."""
    points = inputs.points
    convs = [Neighborhood(p, p, n) for p, n in zip(points, inputs.neighbors)]
    pools = [Neighborhood(q, s, n) for q, s, n in zip(points[1:], points, inputs.pools)]
    return convs, pools


def block_hoods(kpfcn: KPFCN, convs: list[Neighborhood], pools: list[Neighborhood]):
    """(block, its neighbourhood, its KPConv) for every encoder block."""
    for block, (layer, strided) in zip(kpfcn.encoder_blocks, kpfcn.block_layers):
        conv = getattr(block.kpconv, "kpconv", block.kpconv)
        yield block, pools[layer] if strided else convs[layer], conv


def profile_case(case: str, repeats: int, table: bool) -> None:
    relative, _ = CASES[case]
    cloud = read_cloud(relative).astype("float64")
    model = cached_model(case)
    kpfcn, config = model.kpfcn, model.config

    def pyramid() -> KPFCNInput:
        return KPFCNInput.from_pyramid(
            build_pyramid([cloud], config.kp_first_subsampling_dl, config.neighbor_limits, config.kp_conv_radius)
        )

    def influences() -> None:
        for _, hood, conv in block_hoods(kpfcn, *hoods(inputs)):
            hood.influence(conv.kernel_points, conv.radius, conv.kp_extent)

    inputs = pyramid()
    with FlopCounterMode(display=False) as counter:
        kpfcn(inputs)
    side = round((counter.get_total_flops() / 2) ** (1 / 3))
    left, right = torch.randn(side, side), torch.randn(side, side)
    reference = median_seconds(lambda: left @ right, repeats)
    convs, pools = hoods(inputs)
    features, blocks = inputs.points[0].new_ones((len(inputs.points[0]), 1)), []
    for block, hood, conv in block_hoods(kpfcn, convs, pools):
        hood.influence(conv.kernel_points, conv.radius, conv.kp_extent)
        source = features
        blocks.append(median_seconds(lambda: block(hood, source), repeats))
        features = block(hood, source)
    times = {
        "pyramid + neighbours": median_seconds(pyramid, repeats),
        "influences": median_seconds(influences, repeats),
        "KPFCN forward": median_seconds(lambda: kpfcn(inputs), repeats),
    }
    print(f"{case}, {torch.get_num_threads()} thread(s): points per layer {[len(p) for p in inputs.points]}, "
          f"reference matmul {side}^3 {reference * 1e3:.1f} ms")
    for name, seconds in times.items():
        print(f"  {name:22s} {seconds * 1e3:8.1f} ms  {seconds / reference:5.2f} x ref")
    print("  blocks (ms): " + " ".join(f"{seconds * 1e3:.1f}" for seconds in blocks))
    if table:
        with torch.profiler.profile() as profiler:
            kpfcn(inputs)
        print(profiler.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[1])
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--table", action="store_true", help="print torch.profiler's operator table")
    args = parser.parse_args()
    with torch.no_grad():
        for threads in args.threads:
            torch.set_num_threads(threads)
            for case in args.cases:
                profile_case(case, args.repeats, args.table)


if __name__ == "__main__":
    main()
