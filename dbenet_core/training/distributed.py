"""The processes of a training run: the ``torchrun`` process group, each process's shard of an
epoch's pairs and the decisions every process must take alike."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import torch

from dbenet_core.training.train_config import TrainConfig, TrainingError


@dataclass
class ProcessInfo:
    """This process's rank and the number of training processes (1 without ``torchrun``)."""

    rank: int = 0
    world_size: int = 1

    @property
    def is_main(self) -> bool:
        """Whether this is rank 0, the process that validates and writes the files."""
        return self.rank == 0


def start_process_group(device: str) -> ProcessInfo:
    """Join the ``torchrun`` process group when WORLD_SIZE > 1 (gloo on CPU, nccl on CUDA)."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return ProcessInfo()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo")
    return ProcessInfo(dist.get_rank(), dist.get_world_size())


def unwrap(model) -> torch.nn.Module:
    """The network inside a ``DistributedDataParallel`` wrapper (``model`` itself when unwrapped)."""
    return model.module if hasattr(model, "module") else model


def steps_per_epoch(dataset_size: int, batch: int, world_size: int) -> int:
    """Full batches per epoch across all processes (the remainder of an epoch is dropped)."""
    per_epoch = dataset_size // (batch * world_size)
    if per_epoch == 0:
        raise TrainingError(f"the data set has {dataset_size} pairs, fewer than one batch of {batch} x "
                            f"{world_size} process(es)")
    return per_epoch


def batch_indices(step: int, dataset_size: int, batch: int, process: ProcessInfo, seed: int) -> tuple[int, list[int]]:
    """(epoch, pair indices) of ``step`` for this process: a seeded per-epoch permutation, sharded by rank."""
    epoch, position = divmod(step, steps_per_epoch(dataset_size, batch, process.world_size))
    order = torch.randperm(dataset_size, generator=torch.Generator().manual_seed(seed + epoch)).tolist()
    shard = order[process.rank::process.world_size]
    return epoch, shard[position * batch:(position + 1) * batch]


def out_of_time(config: TrainConfig, run_began: float, process: ProcessInfo) -> bool:
    """Whether ``time_limit_s`` (seconds since ``run_began``, a ``perf_counter`` time) has passed;
    under DDP every process gets the same answer."""
    if config.time_limit_s is None:
        return False
    over = torch.tensor([float(time.perf_counter() - run_began > config.time_limit_s)], device=config.device)
    if process.world_size > 1:
        import torch.distributed as dist

        dist.all_reduce(over, op=dist.ReduceOp.MAX)
    return bool(over.item())
