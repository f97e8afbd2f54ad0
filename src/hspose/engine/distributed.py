"""Where a training process stands: single process or one rank of a ``torchrun`` group, and its device.

    with process_group(config):          # initialises the group when torchrun started us
        context = DistributedContext.current(config.train.device)

Every rank runs the same loop; rank 0 (``is_main``) alone writes checkpoints and logs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os

import torch
import torch.distributed as dist

__all__ = ["DistributedContext", "process_group", "resolve_device"]


def resolve_device(name: str) -> torch.device:
    """``train.device``: "auto" (CUDA when available), or a torch device name that must exist."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"train.device={name} but no CUDA device is available")
    return device


@dataclasses.dataclass(frozen=True)
class DistributedContext:
    distributed: bool
    rank: int
    world: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @classmethod
    def current(cls, device_name: str) -> DistributedContext:
        """This process's rank and world size (from an initialised process group), and its device:
        under DDP on CUDA, the GPU of ``LOCAL_RANK``."""
        distributed = dist.is_available() and dist.is_initialized()
        rank = dist.get_rank() if distributed else 0
        world = dist.get_world_size() if distributed else 1
        device = resolve_device(device_name)
        if distributed and device.type == "cuda":
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
            torch.cuda.set_device(device)
        return cls(distributed, rank, world, device)

    def wrap(self, model: torch.nn.Module) -> torch.nn.Module:
        """The model the loop calls: DistributedDataParallel under a group, else the model itself."""
        if not self.distributed:
            return model
        return torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[self.device.index] if self.device.type == "cuda" else None)


@contextlib.contextmanager
def process_group(device_name: str):
    """Initialise (and at the end destroy) the process group when ``torchrun`` set WORLD_SIZE > 1
    and nobody initialised it yet: NCCL on CUDA, else gloo."""
    started_here = False
    if "WORLD_SIZE" in os.environ and int(os.environ["WORLD_SIZE"]) > 1 and not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() and device_name != "cpu" else "gloo"
        dist.init_process_group(backend)
        started_here = True
    try:
        yield
    finally:
        if started_here:
            dist.destroy_process_group()
