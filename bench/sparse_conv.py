"""Sparse-convolution benchmark on a real 3DMatch fragment with FCGF ResUNetBN2C's layer shapes.

Command (from the repository root)::

    .venv/bin/python bench/sparse_conv.py [--repeats 7] [--threads 1 2] [--output docs/benchmarks/sparse_conv.md]

Voxelises ``../shared/data/3dmatch/redkitchen_0_5/cloud_bin_0.npy`` at 2.5 cm, runs the convolution
chain of ResUNetBN2C (conv1 kernel 5; encoder 32-64-128-256 with residual blocks, decoder with
transposed convolutions onto the encoder sites and skip concatenation; ReLU between layers, no batch
norm) and measures, per distinct layer and for the whole chain:

- forward / backward time (median of ``--repeats``) and kernel-map build time, and which evaluation
  :func:`dbenet_core.sparse.conv.uses_implicit_gemm` picks (implicit GEMM or one GEMM per offset),
- achieved GFLOP/s (``2 * pairs * C_in * C_out`` per forward) and its ratio to the GFLOP/s of one dense
  ``torch.matmul`` of the same total shape ``[pairs, C_in] @ [C_in, C_out]`` timed in the same run,
- peak memory: live torch tensor bytes allocated during one forward + backward (torch profiler memory
  timeline; inputs and weights excluded), and for the chain also the growth of the process
  high-water mark ``ru_maxrss`` (which includes allocator and interpreter overhead),
- where the time goes (torch profiler, self CPU time per operator),
- the whole chain with the implicit GEMM switched off (every layer with a kernel map evaluated as one
  GEMM per offset, as before it existed), interleaved with the default runs in the same process, as the
  before/after reference.

Per-layer figures use the first ``--threads`` value; the whole chain is measured at each value.

The table is written to ``--output`` as Markdown. OpenMP's wait policy is left as the library leaves
it (the default, spinning); on a loaded machine 2 threads then wait for descheduled siblings at every
parallel region (see docs/benchmarks/threads.md), so compare only figures of the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.profiler import ProfilerActivity, profile
from tqdm import tqdm

from dbenet_core.sparse import SparseConv3d, SparseTensor, cat, quantize
from dbenet_core.sparse import conv as sparse_conv
from dbenet_core.sparse.kernel_map import build_kernel_map

REPO_ROOT = Path(__file__).resolve().parents[1]
FRAGMENT = REPO_ROOT.parent / "shared" / "data" / "3dmatch" / "redkitchen_0_5" / "cloud_bin_0.npy"
VOXEL_SIZE = 0.025


@dataclass(frozen=True)
class LayerSpec:
    """One convolution of the chain."""

    name: str
    in_channels: int
    out_channels: int
    kernel_size: int
    stride: int = 1
    transposed: bool = False
    bias: bool = False


def resunet_layers(conv1_kernel_size: int = 5) -> list[LayerSpec]:
    """The convolutions of FCGF's ResUNetBN2C (channels 32, 64, 128, 256; decoder 64, 64, 64, 128)."""
    layers = [LayerSpec("conv1", 1, 32, conv1_kernel_size)]

    def block(name: str, channels: int) -> list[LayerSpec]:
        return [LayerSpec(f"{name}_conv{i}", channels, channels, 3) for i in (1, 2)]

    layers += block("block1", 32)
    for level, (cin, cout) in enumerate([(32, 64), (64, 128), (128, 256)], start=2):
        layers += [LayerSpec(f"conv{level}", cin, cout, 3, stride=2)] + block(f"block{level}", cout)
    for level, (cin, cout) in [(4, (256, 128)), (3, (256, 64)), (2, (128, 64))]:
        layers += [LayerSpec(f"conv{level}_tr", cin, cout, 3, stride=2, transposed=True)]
        layers += block(f"block{level}_tr", cout)
    layers += [LayerSpec("conv1_tr", 96, 64, 1), LayerSpec("final", 64, 32, 1, bias=True)]
    return layers


class ConvChain(nn.Module):
    """ResUNetBN2C's data flow over :func:`resunet_layers` (ReLU, residual blocks, U-Net skips)."""

    def __init__(self, specs: list[LayerSpec]) -> None:
        super().__init__()
        self.specs = {spec.name: spec for spec in specs}
        self.convs = nn.ModuleDict(
            {
                s.name: SparseConv3d(s.in_channels, s.out_channels, s.kernel_size, s.stride, s.bias, s.transposed)
                for s in specs
            }
        )
        self.calls: dict[str, tuple[SparseTensor, SparseTensor | None]] = {}

    def conv(self, name: str, x: SparseTensor, target: SparseTensor | None = None) -> SparseTensor:
        """Apply one convolution and remember its input (for the per-layer measurements)."""
        self.calls[name] = (x, target)
        return self.convs[name](x, target)

    def block(self, name: str, x: SparseTensor) -> SparseTensor:
        """Residual BasicBlock without batch norm: relu(x + conv2(relu(conv1(x))))."""
        hidden = relu(self.conv(f"{name}_conv1", x))
        return relu(x.replace(self.conv(f"{name}_conv2", hidden).feats + x.feats))

    def forward(self, x: SparseTensor) -> SparseTensor:
        """Stride-1 input [N, 1] -> stride-1 output [N, 32]."""
        s1 = self.block("block1", relu(self.conv("conv1", x)))
        s2 = self.block("block2", relu(self.conv("conv2", s1)))
        s4 = self.block("block3", relu(self.conv("conv3", s2)))
        s8 = self.block("block4", relu(self.conv("conv4", s4)))
        up4 = cat(self.block("block4_tr", relu(self.conv("conv4_tr", s8, s4))), s4)
        up2 = cat(self.block("block3_tr", relu(self.conv("conv3_tr", up4, s2))), s2)
        up1 = cat(self.block("block2_tr", relu(self.conv("conv2_tr", up2, s1))), s1)
        return self.conv("final", relu(self.conv("conv1_tr", up1)))


def relu(x: SparseTensor) -> SparseTensor:
    """ReLU on the features."""
    return x.replace(torch.relu(x.feats))


def median_seconds(run: Callable[..., object], repeats: int, setup: Callable[[], object] | None = None) -> float:
    """Median wall time of ``run`` over ``repeats`` calls after one warm-up.

    With ``setup``, each call is ``run(setup())`` and only ``run`` is timed.
    """
    times = []
    for _ in range(repeats + 1):
        arguments = () if setup is None else (setup(),)
        start = time.perf_counter()
        run(*arguments)
        times.append(time.perf_counter() - start)
    return statistics.median(times[1:])


def interleaved_medians(runs: dict[str, Callable[[], object]], repeats: int) -> dict[str, tuple[float, float]]:
    """Median (wall, CPU) seconds of each run, the runs taking turns (so load changes hit all of them alike).

    CPU time (``process_time``, all threads) is the steadier figure on shared cores: time spent
    descheduled does not count.
    """
    for run in runs.values():
        run()
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            wall, cpu = time.perf_counter(), time.process_time()
            run()
            times[name].append((time.perf_counter() - wall, time.process_time() - cpu))
    return {
        name: (statistics.median(w for w, _ in values), statistics.median(c for _, c in values))
        for name, values in times.items()
    }


def per_offset_only(run: Callable[[], object]) -> Callable[[], None]:
    """``run`` with every convolution evaluated as one GEMM per kernel offset (no implicit GEMM)."""

    def forced() -> None:
        saved = sparse_conv.IMPLICIT_GEMM_CHANNELS
        sparse_conv.IMPLICIT_GEMM_CHANNELS = 0
        try:
            run()
        finally:
            sparse_conv.IMPLICIT_GEMM_CHANNELS = saved

    return forced


def peak_tensor_bytes(run: Callable[[], object]) -> int:
    """Peak live bytes of torch CPU tensors allocated while ``run`` executes (profiler memory timeline)."""
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True, record_shapes=True, with_stack=True) as prof:
        run()
    with tempfile.TemporaryDirectory() as folder, warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        path = Path(folder) / "timeline.json"
        prof.export_memory_timeline(str(path), device="cpu")
        _, sizes = json.loads(path.read_text())
    return max((sum(sample) for sample in sizes), default=0)


def max_rss_bytes() -> int:
    """High-water mark of this process's resident memory (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


@dataclass
class LayerResult:
    """Measurements of one distinct layer."""

    names: list[str]
    spec: LayerSpec
    in_stride: int
    sites_in: int
    sites_out: int
    pairs: int
    path: str
    map_seconds: float
    forward_seconds: float
    backward_seconds: float
    dense_seconds: float
    peak_bytes: int
    grid_bytes: int
    map_key: tuple[int, int, int, int]

    @property
    def flop(self) -> float:
        """Forward FLOP: 2 * pairs * C_in * C_out."""
        return 2.0 * self.pairs * self.spec.in_channels * self.spec.out_channels


def map_arguments(spec: LayerSpec, x: SparseTensor, out: SparseTensor) -> tuple[torch.Tensor, torch.Tensor, int]:
    """(in_coords, out_coords, offset_stride) of the kernel map the layer uses (transposed: the encoder's)."""
    if spec.transposed:
        return out.coords, x.coords, out.stride
    return x.coords, out.coords, x.stride


def bounding_box_cells(coords: torch.Tensor, stride: int) -> int:
    """Sites of the axis-aligned box around ``coords`` at this tensor stride (what a dense grid would hold)."""
    extent = (coords[:, 1:].max(dim=0).values - coords[:, 1:].min(dim=0).values) // stride + 1
    return int(extent.prod())


def dense_matmul_seconds(rows: int, in_channels: int, out_channels: int, repeats: int) -> float:
    """Median time of one dense ``torch.matmul`` ``[rows, C_in] @ [C_in, C_out]`` (the GFLOP/s reference)."""
    left = torch.randn(rows, in_channels)
    right = torch.randn(in_channels, out_channels)
    return median_seconds(lambda: torch.matmul(left, right), repeats)


def measure_layer(names: list[str], conv: SparseConv3d, spec: LayerSpec, x: SparseTensor,
                  target: SparseTensor | None, repeats: int) -> LayerResult:
    """Time, FLOP rate and memory of one layer on its recorded input (kernel map already cached)."""
    with torch.no_grad():
        out = conv(x, target)
    in_coords, out_coords, offset_stride = map_arguments(spec, x, out)
    if spec.kernel_size == 1 and out.coords is x.coords:
        pairs, path, map_seconds = len(x), "pointwise GEMM", 0.0
    else:
        maps_before = len(x.cache)
        kernel_map = x.cache.kernel_map(in_coords, out_coords, spec.kernel_size, offset_stride)
        if len(x.cache) != maps_before:
            raise RuntimeError(f"{spec.name}: the benchmark did not find the layer's cached kernel map")
        if spec.transposed:
            kernel_map = kernel_map.transposed()
        pairs = kernel_map.num_pairs
        path = "implicit GEMM" if sparse_conv.uses_implicit_gemm(kernel_map, spec.in_channels) else "per offset"
        map_seconds = median_seconds(
            lambda: build_kernel_map(in_coords, out_coords, spec.kernel_size, offset_stride), repeats
        )

    def forward() -> None:
        with torch.no_grad():
            conv(x, target)

    def trainable_output() -> SparseTensor:
        return conv(x.replace(x.feats.detach().requires_grad_(True)), target)

    def backward(output: SparseTensor) -> None:
        output.feats.backward(torch.ones_like(output.feats))

    def forward_backward() -> None:
        backward(trainable_output())

    return LayerResult(
        names=names,
        spec=spec,
        in_stride=x.stride,
        sites_in=len(x),
        sites_out=len(out),
        pairs=pairs,
        path=path,
        map_seconds=map_seconds,
        forward_seconds=median_seconds(forward, repeats),
        backward_seconds=median_seconds(backward, repeats, setup=trainable_output),
        dense_seconds=dense_matmul_seconds(pairs, spec.in_channels, spec.out_channels, repeats),
        peak_bytes=peak_tensor_bytes(forward_backward),
        grid_bytes=bounding_box_cells(out.coords, out.stride) * (spec.in_channels + spec.out_channels) * 4,
        map_key=(id(in_coords), id(out_coords), spec.kernel_size, offset_stride),
    )


@dataclass
class ChainResult:
    """Measurements of the whole chain at one thread count."""

    threads: int
    cold_forward_seconds: float
    warm_forward_seconds: float
    per_offset_cold_forward_seconds: float
    per_offset_warm_forward_seconds: float
    warm_forward_cpu_seconds: float
    per_offset_warm_forward_cpu_seconds: float
    cold_forward_cpu_seconds: float
    per_offset_cold_forward_cpu_seconds: float
    train_forward_seconds: float
    backward_seconds: float
    peak_bytes: int
    operator_shares: list[tuple[str, float, float]]


def chain_input(coords: torch.Tensor, requires_grad: bool = False) -> SparseTensor:
    """A new input tensor (new kernel-map cache) of ones on ``coords``."""
    return SparseTensor(coords, torch.ones(len(coords), 1, requires_grad=requires_grad))


def rss_growth_bytes(chain: ConvChain, coords: torch.Tensor) -> int:
    """Growth of ``ru_maxrss`` over the first forward + backward of the process."""
    before = max_rss_bytes()
    chain(chain_input(coords, True)).feats.sum().backward()
    return max_rss_bytes() - before


def measure_chain(chain: ConvChain, coords: torch.Tensor, repeats: int, threads: int) -> ChainResult:
    """Whole-chain timings; 'cold' builds every kernel map (a new input tensor, as for each new cloud)."""
    torch.set_num_threads(threads)

    def inference(x: SparseTensor) -> None:
        with torch.no_grad():
            chain(x)

    def train_step() -> None:
        chain(chain_input(coords, True)).feats.sum().backward()

    warm_input = chain_input(coords)
    forwards = {
        "cold": lambda: inference(chain_input(coords)),
        "warm": lambda: inference(warm_input),
    }
    forwards |= {f"per offset {name}": per_offset_only(run) for name, run in list(forwards.items())}
    medians = interleaved_medians(forwards, repeats)
    train_forward = median_seconds(chain, repeats, setup=lambda: chain_input(coords, True))
    backward = median_seconds(
        lambda out: out.feats.sum().backward(), repeats, setup=lambda: chain(chain_input(coords, True))
    )
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        train_step()
    events = [e for e in prof.key_averages() if e.key.startswith("aten::")]
    total = sum(e.self_cpu_time_total for e in events)
    top = sorted(events, key=lambda e: e.self_cpu_time_total, reverse=True)[:10]
    shares = [(e.key, e.self_cpu_time_total / 1e3, e.self_cpu_time_total / total) for e in top]
    return ChainResult(
        threads, medians["cold"][0], medians["warm"][0], medians["per offset cold"][0], medians["per offset warm"][0],
        medians["warm"][1], medians["per offset warm"][1], medians["cold"][1], medians["per offset cold"][1],
        train_forward, backward, peak_tensor_bytes(train_step), shares,
    )


def distinct_layers(chain: ConvChain) -> dict[tuple, list[str]]:
    """Layer names grouped by (input stride, shape, kernel, stride, transposed): same shape and same kernel map."""
    groups: dict[tuple, list[str]] = {}
    for name, (x, _) in chain.calls.items():
        spec = chain.specs[name]
        key = (x.stride, spec.in_channels, spec.out_channels, spec.kernel_size, spec.stride, spec.transposed)
        groups.setdefault(key, []).append(name)
    return groups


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
        f"Input: 3DMatch 7-scenes-redkitchen fragment 0 (`{FRAGMENT.relative_to(REPO_ROOT.parent)}`) voxelised at "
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fragment", type=Path, default=FRAGMENT, help="3DMatch fragment .npy [N, 3] metres")
    parser.add_argument("--repeats", type=int, default=7, help="timed runs per measurement (the median is reported)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2],
                        help="torch.set_num_threads values for the whole chain; per-layer figures use the first")
    parser.add_argument("--output", type=Path, default=REPO_ROOT / "docs" / "benchmarks" / "sparse_conv.md")
    args = parser.parse_args(argv)
    if not args.fragment.is_file():
        print(f"fragment not found: {args.fragment} (the real data lives in ../shared/data)", file=sys.stderr)
        return 1
    torch.set_num_threads(args.threads[0])
    torch.manual_seed(0)
    coords, _, _ = quantize(np.load(args.fragment), VOXEL_SIZE)
    chain = ConvChain(resunet_layers())
    rss_growth = rss_growth_bytes(chain, coords)
    chains = [measure_chain(chain, coords, args.repeats, threads) for threads in args.threads]
    torch.set_num_threads(args.threads[0])
    with torch.no_grad():
        chain(SparseTensor(coords, torch.ones(len(coords), 1)))
    level_sites = {x.stride: len(x) for x, _ in chain.calls.values()}
    layers = [
        measure_layer(names, chain.convs[names[0]], chain.specs[names[0]], *chain.calls[names[0]], args.repeats)
        for names in tqdm(distinct_layers(chain).values(), desc="layers")
    ]
    command = ".venv/bin/python bench/sparse_conv.py " + " ".join(argv if argv is not None else sys.argv[1:])
    report = render(layers, chains, rss_growth, level_sites, command.strip(), machine_description(args.threads),
                    args.repeats)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(report)
    print(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
