"""Measurements of the sparse-convolution benchmark (bench/sparse_conv.py): wall / CPU time
medians, peak tensor memory, and the figures of one layer and of the whole chain."""

from __future__ import annotations

import json
import resource
import statistics
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from dbenet_core.sparse import SparseConv3d, SparseTensor
from dbenet_core.sparse import conv as sparse_conv
from dbenet_core.sparse.kernel_map import build_kernel_map
from sparse_conv_chain import ConvChain, LayerSpec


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

