"""Sparse-convolution benchmark on a real 3DMatch fragment with FCGF ResUNetBN2C's layer shapes.

Command (from the repository root)::

    .venv/bin/python bench/sparse_conv.py [--repeats 7] [--threads 1 2] [--output docs/benchmarks/sparse_conv.md]

Voxelises ``3dmatch/redkitchen_0_5/cloud_bin_0.npy`` of the real data folder (``DBENET_SHARED_DATA``,
default ``../shared/data``) at 2.5 cm, runs the convolution chain of ResUNetBN2C (conv1 kernel 5;
encoder 32-64-128-256 with residual blocks, decoder with transposed convolutions onto the encoder
sites and skip concatenation; ReLU between layers, no batch norm) and measures, per distinct layer
and for the whole chain:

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
import sys
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from dbenet_core.sparse import SparseTensor, quantize
from sparse_conv_chain import FRAGMENT, REPO_ROOT, VOXEL_SIZE, ConvChain, distinct_layers, resunet_layers
from sparse_conv_measure import measure_chain, measure_layer, rss_growth_bytes
from sparse_conv_report import machine_description, render


def main(argv: list[str] | None = None) -> int:
    """Measure the layers and the chain, write the Markdown report to ``--output`` and print it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fragment", type=Path, default=FRAGMENT, help="3DMatch fragment .npy [N, 3] metres")
    parser.add_argument("--repeats", type=int, default=7, help="timed runs per measurement (the median is reported)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2],
                        help="torch.set_num_threads values for the whole chain; per-layer figures use the first")
    parser.add_argument("--output", type=Path, default=REPO_ROOT / "docs" / "benchmarks" / "sparse_conv.md")
    args = parser.parse_args(argv)
    if not args.fragment.is_file():
        print(f"fragment not found: {args.fragment} (the real data folder: DBENET_SHARED_DATA, default ../shared/data)", file=sys.stderr)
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
