"""``torch.distributed`` for the training stages: one process per device, launched by torchrun.

``torchrun --nproc_per_node K -m lifd train imagine ...`` sets ``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK`` and the rendezvous variables; :func:`init_from_env` joins the process group
(NCCL on CUDA, gloo on the CPU) and picks the device. Without those variables everything runs
in one process and no group is created. Gradients are averaged by
``torch.nn.parallel.DistributedDataParallel`` around each stage's objective module; every rank
draws its own windows (``TrainData.draw(..., rank=rank)``) and its own flow noise (a generator
seeded with ``seed + rank``), and only rank 0 writes logs, TensorBoard events and checkpoints.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn

__all__ = ["Dist", "all_equal", "init_from_env", "shutdown", "wrap"]


@dataclass(frozen=True)
class Dist:
    """Where this process stands in the run.

    Attributes:
        rank: global rank (0 alone).
        world: number of processes (1 alone).
        local_rank: rank on this machine (selects the GPU).
        device: this process's device.
    """

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def is_main(self) -> bool:
        """Rank 0: the process that logs and checkpoints."""
        return self.rank == 0

    @property
    def active(self) -> bool:
        """A process group with more than one process is running."""
        return self.world > 1

    def barrier(self) -> None:
        """Wait for every rank (no-op alone)."""
        if self.active:
            dist.barrier()

    def mean(self, value: float) -> float:
        """The mean of a scalar over all ranks (the value itself alone)."""
        if not self.active:
            return value
        t = torch.tensor([value], dtype=torch.float64, device=self._collective_device)
        dist.all_reduce(t)
        return float(t.item()) / self.world

    def broadcast(self, obj: Any) -> Any:  # noqa: ANN401 - any picklable object
        """Rank 0's ``obj`` on every rank."""
        if not self.active:
            return obj
        box = [obj]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    @property
    def _collective_device(self) -> torch.device:
        return self.device if dist.get_backend() == "nccl" else torch.device("cpu")


def init_from_env(device: str | None = None) -> Dist:
    """Join the torchrun process group if the environment describes one.

    Args:
        device: force ``"cpu"`` or ``"cuda"``; default CUDA when available.

    Returns:
        This process's :class:`Dist` (rank 0 of 1 without torchrun).
    """
    cuda = torch.cuda.is_available() if device is None else device.startswith("cuda")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = torch.device(f"cuda:{local}") if cuda else torch.device("cpu")
    if cuda:
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if cuda else "gloo")
    return Dist(rank=rank, world=world, local_rank=local, device=dev)


def wrap(module: nn.Module, where: Dist) -> nn.Module:
    """``module`` under DDP when several processes run, else itself.

    ``find_unused_parameters`` is on: an ablation or a window without targets can leave part
    of a stage's parameters out of one step's loss.
    """
    if not where.active:
        return module
    ids = [where.device.index] if where.device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(module, device_ids=ids, find_unused_parameters=True)


def shutdown() -> None:
    """Leave the process group if one was joined."""
    if dist.is_initialized():
        dist.destroy_process_group()


def all_equal(tensor: Tensor, where: Dist) -> bool:
    """Whether ``tensor`` is bitwise equal on every rank (for tests and sanity checks)."""
    if not where.active:
        return True
    flat = tensor.detach().reshape(-1).to(torch.float64).cpu()
    gathered = [torch.empty_like(flat) for _ in range(where.world)]
    dist.all_gather(gathered, flat)
    return all(torch.equal(g, flat) for g in gathered)
