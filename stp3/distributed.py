"""Where a process sits in a (possibly 1-process) torchrun job, its set-up and reductions, and the data order.

Used by training (and by anything else that runs under torchrun); imports nothing of the project but the errors.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Iterator, Optional

import torch
import torch.distributed as dist
from torch.utils.data import Sampler

from stp3.errors import UserError


@dataclass
class DistInfo:
    """Where this process sits in a (possibly 1-process) job."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def setup_distributed(device: Optional[str] = None) -> DistInfo:
    """Initialise torch.distributed from torchrun's environment when WORLD_SIZE > 1.

    Backend: nccl on CUDA, gloo on CPU. ``device`` = "cpu" | "cuda" | None (CUDA when available).
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() if device is None else device.startswith("cuda")
    if use_cuda and not torch.cuda.is_available():
        raise UserError("--device cuda was asked for but no CUDA device is visible; use --device cpu")
    dev = (
        torch.device("cuda", local_rank % max(torch.cuda.device_count(), 1))
        if use_cuda
        else torch.device("cpu")
    )
    if use_cuda:
        torch.cuda.set_device(dev)
    if world_size > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo", init_method="env://")
    return DistInfo(rank=rank, world_size=world_size, local_rank=local_rank, device=dev)


def cleanup_distributed() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def all_reduce(t: torch.Tensor, info: DistInfo, op=None) -> torch.Tensor:
    """Reduce ``t`` (any shape) in place over the job (SUM unless ``op``); a no-op in a 1-process job."""
    if info.distributed:
        dist.all_reduce(t, op=op or dist.ReduceOp.SUM)
    return t


# ---------------------------------------------------------------------------------------------- data order


class EpochSampler(Sampler):
    """This rank's sample indices for one epoch; the order is a pure function of (seed, epoch).

    Like DistributedSampler: a permutation of range(n) (or range(n) unshuffled), padded by wrapping around to a
    multiple of ``world_size``, and rank r takes positions r, r + W, r + 2W, ... ``set_epoch(epoch, skip)``
    drops the first ``skip`` of this rank's indices, which is how a resumed run re-enters an epoch mid-way.
    """

    def __init__(self, n: int, world_size: int = 1, rank: int = 0, shuffle: bool = True, seed: int = 0):
        self.n, self.world_size, self.rank, self.shuffle, self.seed = n, world_size, rank, shuffle, seed
        self.epoch, self.skip = 0, 0
        self.per_rank = math.ceil(n / world_size) if n else 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        self.epoch, self.skip = epoch, skip

    def indices(self) -> list[int]:
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
            order = torch.randperm(self.n, generator=g).tolist()
        else:
            order = list(range(self.n))
        total = self.per_rank * self.world_size
        order = (order * (total // max(self.n, 1) + 1))[:total]  # wrap-around padding
        return order[self.rank :: self.world_size][self.skip :]

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices())

    def __len__(self) -> int:
        return max(self.per_rank - self.skip, 0)
