"""Multi-process data-parallel training on torch DDP, launched by torchrun.

``torchrun --standalone --nproc_per_node=N -m mof_core.train.cli CONFIG --data … --out …``
starts N processes with RANK / WORLD_SIZE / LOCAL_RANK / MASTER_ADDR / MASTER_PORT in their
environment. `init_distributed` reads them and joins the process group: ``gloo`` on CPU (what
this 2-core machine shows with 2 processes), ``nccl`` when the device is CUDA (one GPU per
process, ``cuda:LOCAL_RANK``). Without those variables it returns a single-process context and
nothing else changes.

Data parallelism: every rank builds the same policy and normalizer, DDP broadcasts rank 0's
parameters at wrap time, every rank draws a disjoint shard of each epoch's permutation, and the
gradients are averaged over ranks in backward (all-reduce), so after every optimizer step the
parameters are identical on all ranks. Only rank 0 writes checkpoints and logs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn


@dataclass(frozen=True)
class DistributedContext:
    """Where this process stands in a (possibly single-process) run."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: str = "cpu"

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()


def init_distributed(device: str = "cpu") -> DistributedContext:
    """Join the torchrun process group if this process was started by torchrun (see module doc)."""
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        return DistributedContext(device=device)
    rank = int(os.environ["RANK"])
    world = int(os.environ["WORLD_SIZE"])
    local = int(os.environ.get("LOCAL_RANK", rank))
    if world < 1 or not 0 <= rank < world:
        raise ValueError(f"bad torchrun environment: RANK={rank}, WORLD_SIZE={world}")
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r} requested but CUDA is not available")
        torch.cuda.set_device(local)
        device = f"cuda:{local}"
        backend = "nccl"
    else:
        backend = "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, rank=rank, world_size=world)
    return DistributedContext(rank=rank, world_size=world, local_rank=local, device=device)


def shutdown_distributed(ctx: DistributedContext) -> None:
    if ctx.enabled and dist.is_initialized():
        dist.destroy_process_group()


class LossModule(nn.Module):
    """``forward(batch) = policy.compute_loss(batch)``, so that DDP (which hooks ``forward``)
    can wrap a policy whose training entry point is ``compute_loss``."""

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return self.policy.compute_loss(batch)  # type: ignore[operator]


def wrap_for_training(policy: nn.Module, ctx: DistributedContext) -> nn.Module:
    """The module to call with a batch: DDP around `LossModule` when distributed.

    ``find_unused_parameters=True`` because some variants leave parameters out of a loss
    (e.g. the router of a model trained as an ensemble).
    """
    module = LossModule(policy)
    if not ctx.enabled:
        return module
    device_ids = [ctx.local_rank] if ctx.device.startswith("cuda") else None
    return nn.parallel.DistributedDataParallel(module, device_ids=device_ids, find_unused_parameters=True)


def all_reduce_mean(value: float, ctx: DistributedContext) -> float:
    """The mean of a float over all ranks (for logging)."""
    if not ctx.enabled:
        return float(value)
    t = torch.tensor([float(value)], dtype=torch.float64, device=ctx.device)
    dist.all_reduce(t)
    return float(t.item()) / ctx.world_size
