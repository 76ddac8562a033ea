"""Data-parallel training under ``torchrun``: the process's place in the world, the process
group and the ``DistributedDataParallel`` wrapper (``torch.distributed``; gloo on CPU, NCCL
with CUDA).

``torchrun --nproc_per_node=N -m lssm_cli fit-model ...`` starts N processes and tells each
its ``RANK``, ``LOCAL_RANK`` and ``WORLD_SIZE``; ``World.from_env`` reads them (none: one
process). Every process reads the same data and draws the same global batch of windows with
the same seed; each trains on its rows of it (``World.rows``), and DDP averages the
gradients, so with equal shares the update is the one process's on the whole batch. Rank 0
alone writes the checkpoint, ``metrics.jsonl``, TensorBoard and messages.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

from lssm_cli.errors import UsageError


@dataclass(frozen=True)
class World:
    """This process's place among the training processes (one process: rank 0 of 1)."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @classmethod
    def from_env(cls) -> "World":
        """The world ``torchrun`` describes in ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK``."""
        try:
            return cls(int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)),
                       int(os.environ.get("LOCAL_RANK", 0)))
        except ValueError:
            raise UsageError("RANK, WORLD_SIZE and LOCAL_RANK must be integers (torchrun sets them)") from None

    @property
    def main(self) -> bool:
        """This process writes the outputs."""
        return self.rank == 0

    def rows(self, batch_size: int) -> slice:
        """This process's rows of a global batch (equal shares; refused otherwise, as
        unequal shares would weight the rows unequally in the averaged gradient)."""
        if batch_size % self.size:
            raise UsageError(f"train.batch_size {batch_size} is not divisible by the {self.size} training processes")
        share = batch_size // self.size
        return slice(self.rank * share, (self.rank + 1) * share)


def device_for(name: str, world: World) -> torch.device:
    """The device ``train.device`` names: ``auto`` is CUDA where available (under torchrun
    the GPU of ``LOCAL_RANK``), else the CPU."""
    if name == "cpu" or (name == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise UsageError("train.device=cuda but torch sees no CUDA device")
    return torch.device("cuda", world.local_rank % torch.cuda.device_count())


@contextmanager
def process_group(world: World, device: torch.device) -> Iterator[None]:
    """Joins the process group of ``world`` for the block (NCCL on CUDA, else gloo; nothing
    for one process, or where the caller already joined one)."""
    if world.size == 1 or dist.is_initialized():
        yield
        return
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo", rank=world.rank, world_size=world.size)
    try:
        yield
    finally:
        dist.destroy_process_group()


class LossModule(nn.Module):
    """``model.loss`` as ``forward``, which DDP wraps (it syncs gradients of what its forward
    ran)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, *args, **kwargs):
        return self.model.loss(*args, **kwargs)


def data_parallel(model: nn.Module, world: World, device: torch.device) -> nn.Module:
    """``model.loss`` behind DDP where ``world`` has several processes, else as it is."""
    if world.size == 1:
        return LossModule(model)
    return nn.parallel.DistributedDataParallel(LossModule(model), device_ids=[device.index] if device.type == "cuda" else None)


def mean_over(world: World, values: torch.Tensor) -> torch.Tensor:
    """The mean of ``values`` over the processes (itself for one)."""
    if world.size == 1:
        return values
    values = values.clone()
    dist.all_reduce(values)
    return values / world.size
