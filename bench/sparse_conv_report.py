"""The Markdown report of the sparse-convolution benchmark (bench/sparse_conv.py): per-layer
table, whole-chain table, targets met or missed, and where the time goes."""

from __future__ import annotations

import os
import platform
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path

import torch

from sparse_conv_chain import FRAGMENT, REPO_ROOT, VOXEL_SIZE
from sparse_conv_measure import ChainResult, LayerResult


def machine_description(threads: list[int]) -> str:
    """CPU model, core count, threads used, torch version."""
    model = platform.processor() or "unknown CPU"
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    return (
        f"{model}, {os.cpu_count()} cores shared with other jobs (load average {load} when the report was written), "
        f"torch.set_num_threads {' and '.join(map(str, threads))}, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'default')}, "
        f"torch {torch.__version__} ({torch.backends.cpu.get_cpu_capability()}), no GPU, Python {platform.python_version()}"
    )


def megabytes(value: float) -> str:
    """``value`` bytes in MiB, one decimal."""
    return f"{value / 2**20:.1f}"


CHAIN_TARGET_SECONDS = 0.3
LAYER_RATIO_TARGET = 0.5


def target_lines(layers: list[LayerResult], chains: list[ChainResult]) -> list[str]:
    """Met / missed for the cached-map chain forward (< CHAIN_TARGET_SECONDS) and every layer's dense ratio."""
    lines = [
        f"- chain forward, kernel maps cached, {c.threads} thread{'s' if c.threads > 1 else ''}: "
        f"{c.warm_forward_seconds * 1e3:.0f} ms wall ({c.warm_forward_cpu_seconds * 1e3:.0f} ms CPU), "
        f"target < {CHAIN_TARGET_SECONDS * 1e3:.0f} ms: "
        f"{'met' if c.warm_forward_seconds < CHAIN_TARGET_SECONDS else 'MISSED'}"
        for c in chains
    ]
    low = [r for r in layers if r.dense_seconds / r.forward_seconds < LAYER_RATIO_TARGET]
    missed = ", ".join(f"{r.names[0]} {r.dense_seconds / r.forward_seconds:.2f}" for r in low)
    lines.append(
        f"- every layer at >= {LAYER_RATIO_TARGET} of dense-GEMM throughput ({chains[0].threads} thread"
        f"{'s' if chains[0].threads > 1 else ''}): " + (f"MISSED by {missed}" if low else "met")
    )
    return lines


def render(layers: list[LayerResult], chains: list[ChainResult], rss_growth: int, level_sites: dict[int, int],
           command: str, machine: str, repeats: int) -> str:
    """The Markdown report (per-layer table at ``chains[0].threads``)."""
    chain = chains[0]
    lines = [
        "# Sparse convolution benchmark (dbenet_core.sparse)",
        "",
        f"Command (from the repository root): `{command}`  ",
        f"Machine: {machine}  ",
        f"Date: {datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}; every time is the median of {repeats} runs "
        "after one warm-up (other jobs share the cores, so compare only figures of the same run).",
        "",
        f"Input: 3DMatch 7-scenes-redkitchen fragment 0 (`{os.path.relpath(FRAGMENT, REPO_ROOT.parent)}`) voxelised at "
        f"{VOXEL_SIZE} m: " + ", ".join(f"{n} sites at stride {s}" for s, n in sorted(level_sites.items())) + ".",
        "",
        "Layers: FCGF ResUNetBN2C's convolutions (conv1 kernel 5), ReLU between them, residual blocks and U-Net "
        "skip concatenation, no batch norm. "
        f"Per-layer figures at torch.set_num_threads({chain.threads}); "
        "'path' is the evaluation `uses_implicit_gemm` picks (implicit GEMM over a dense neighbour table, or "
        "gather -> GEMM -> scatter-add per kernel offset; kernel size 1 onto the same sites is one GEMM without a "
        "kernel map). Identical layers (same input sites, shape and kernel map) are measured "
        "once. GFLOP/s counts `2 * pairs * C_in * C_out` per forward (pairs include the centre offset); the dense "
        "reference is one `torch.matmul` of `[pairs, C_in] @ [C_in, C_out]` timed in the same run. Backward "
        "computes both feature and weight gradients (twice the forward FLOP). Peak memory: torch tensor bytes "
        "allocated during one forward + backward of the layer (inputs and weights excluded); 'dense grid' is what "
        "the output's bounding box would hold at `C_in + C_out` float32 channels, for scale.",
        "",
        "| layer(s) | stride in | C_in->C_out | k | sites in->out | pairs | path | map ms | fwd ms | fwd GFLOP/s | "
        "dense GFLOP/s | ratio | bwd ms | bwd GFLOP/s | peak MB | dense grid MB |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in layers:
        kind = f"{r.spec.in_channels}->{r.spec.out_channels}" + (" tr" if r.spec.transposed else "") + (
            f" s{r.spec.stride}" if r.spec.stride > 1 else ""
        )
        lines.append(
            f"| {', '.join(r.names)} | {r.in_stride} | {kind} | {r.spec.kernel_size} | {r.sites_in}->{r.sites_out} | "
            f"{r.pairs} | {r.path} | {r.map_seconds * 1e3:.1f} | {r.forward_seconds * 1e3:.1f} | "
            f"{r.flop / r.forward_seconds / 1e9:.1f} | {r.flop / r.dense_seconds / 1e9:.1f} | "
            f"{r.dense_seconds / r.forward_seconds:.2f} | {r.backward_seconds * 1e3:.1f} | "
            f"{2 * r.flop / r.backward_seconds / 1e9:.1f} | {megabytes(r.peak_bytes)} | {megabytes(r.grid_bytes)} |"
        )
    flop = sum(len(r.names) * r.flop for r in layers)
    dense = sum(len(r.names) * r.dense_seconds for r in layers)
    convolutions = sum(len(r.names) for r in layers)
    map_seconds = sum({r.map_key: r.map_seconds for r in layers}.values())
    wide = [r for r in layers if min(r.spec.in_channels, r.spec.out_channels) >= 64]
    wide_ratio = min(r.dense_seconds / r.forward_seconds for r in wide)
    def row(label: str, value: Callable[[ChainResult], str]) -> str:
        return f"| {label} | " + " | ".join(value(c) for c in chains) + " |"

    def ms(seconds: float) -> str:
        return f"{seconds * 1e3:.0f} ms"

    lines += [
        "",
        f"## Whole chain (all {convolutions} convolutions)",
        "",
        "| measurement | " + " | ".join(f"{c.threads} thread{'s' if c.threads > 1 else ''}" for c in chains) + " |",
        "|---|" + "---|" * len(chains),
        row("forward, inference, new input (kernel maps built)", lambda c: ms(c.cold_forward_seconds)),
        row("forward, inference, kernel maps cached", lambda c: ms(c.warm_forward_seconds)),
        row("same, implicit GEMM off (every kernel-map layer one GEMM per offset, as before)", lambda c: ms(c.per_offset_warm_forward_seconds)),
        row("speed-up of the cached forward over implicit GEMM off",
            lambda c: f"{c.per_offset_warm_forward_seconds / c.warm_forward_seconds:.2f}x"),
        row("new input, implicit GEMM off", lambda c: ms(c.per_offset_cold_forward_seconds)),
        row("speed-up of the new-input forward over implicit GEMM off",
            lambda c: f"{c.per_offset_cold_forward_seconds / c.cold_forward_seconds:.2f}x"),
        row("CPU time of the cached forward, all threads (process_time)", lambda c: ms(c.warm_forward_cpu_seconds)),
        row("same, implicit GEMM off", lambda c: ms(c.per_offset_warm_forward_cpu_seconds)),
        row("CPU-time speed-up of the cached forward over implicit GEMM off",
            lambda c: f"{c.per_offset_warm_forward_cpu_seconds / c.warm_forward_cpu_seconds:.2f}x"),
        row("CPU time of the new-input forward", lambda c: ms(c.cold_forward_cpu_seconds)),
        row("same, implicit GEMM off", lambda c: ms(c.per_offset_cold_forward_cpu_seconds)),
        row("CPU-time speed-up of the new-input forward over implicit GEMM off",
            lambda c: f"{c.per_offset_cold_forward_cpu_seconds / c.cold_forward_cpu_seconds:.2f}x"),
        row("kernel maps + strided sites of one cloud (difference)",
            lambda c: ms(c.cold_forward_seconds - c.warm_forward_seconds)),
        row("forward, training (autograd on, maps built)", lambda c: ms(c.train_forward_seconds)),
        row("backward (features and weights)", lambda c: ms(c.backward_seconds)),
        row("forward GFLOP/s (maps cached)", lambda c: f"{flop / c.warm_forward_seconds / 1e9:.1f}"),
        row("peak torch tensor memory, forward + backward", lambda c: f"{megabytes(c.peak_bytes)} MB"),
        "",
        f"At {chain.threads} thread{'s' if chain.threads > 1 else ''}: {flop / 1e9:.2f} GFLOP per forward; dense "
        f"matmul of the same layer shapes {flop / dense / 1e9:.1f} GFLOP/s, ratio sparse / dense (chain) "
        f"{dense / chain.warm_forward_seconds:.2f}; lowest per-layer ratio among layers with >= 64 channels "
        f"{wide_ratio:.2f}; sum of the per-layer map build times, each distinct map once, {map_seconds * 1e3:.0f} ms; "
        f"growth of process ru_maxrss over the first forward + backward {megabytes(rss_growth)} MB.",
        "",
        "`ru_maxrss` is the process's resident high-water mark: it only grows, includes allocator caching and the "
        "interpreter, and misses peaks lower than an earlier one, so it is measured once, on the first chain run "
        "right after start-up; the profiler figure counts live torch tensor bytes only (tracemalloc does not see "
        "torch's allocations at all).",
        "",
        "## Targets",
        "",
        *target_lines(layers, chains),
        "",
        f"## Where the time goes (one training step: forward with map building + backward, {chain.threads} thread"
        f"{'s' if chain.threads > 1 else ''})",
        "",
        "| operator | self CPU ms | share |",
        "|---|---|---|",
    ]
    lines += [f"| `{name}` | {self_ms:.1f} | {share:.0%} |" for name, self_ms, share in chain.operator_shares]
    share = {name: value for name, _, value in chain.operator_shares}
    moving = sum(share.get(name, 0.0) for name in ("aten::index_select", "aten::scatter_add_", "aten::index_add_"))
    lines += [
        "",
        f"Summary: GEMMs take {share.get('aten::mm', 0.0):.0%} of the operator time, gathers and scatter-adds "
        f"{moving:.0%}; building the kernel maps of a new cloud costs "
        f"{(chain.cold_forward_seconds - chain.warm_forward_seconds) / chain.cold_forward_seconds:.0%} of its "
        "inference forward.",
        "",
        "`aten::mm` is the GEMM of each kernel offset, `aten::index_select` the gather of input rows and "
        "`aten::index_add_` the scatter-add into output rows (its CPU kernel shows up as `aten::scatter_add_`); backward runs the same three on the transposed map plus one GEMM per offset for the weight gradient; the implicit-GEMM layers show up as one `index_select` + `mm` (`addmm_` for the weight gradient) per block of output rows. Kernel-map building "
        "(packing, one dense-table or binary-search lookup for all offsets, `nonzero`) shows up as `aten::index`, "
        "`aten::nonzero`, `aten::full`, `aten::unique` etc.; its total is the cold - cached difference above.",
        "",
    ]
    return "\n".join(lines)

