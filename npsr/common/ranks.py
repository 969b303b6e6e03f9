"""Processes under torchrun: the rank of this one, the number of them, and their meeting points.

Training shares each batch among the ranks (``train``); a scene shares its windows (``scene``).
Outside torchrun (no ``WORLD_SIZE`` above 1) every function here is a no-op for one process.
"""
from __future__ import annotations

import os


def rank_and_world() -> tuple[int, int]:
    """(rank, world) under torchrun, joining its process group on first use (NCCL where CUDA is
    available, else gloo), else (0, 1). Each rank's CUDA device is its ``LOCAL_RANK``."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1
    import torch
    import torch.distributed as dist
    if not dist.is_initialized():
        if torch.cuda.is_available():
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), world


def barrier() -> None:
    """Wait for every rank (nothing to wait for in one process)."""
    import torch.distributed as dist
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def share(value: object, source: int = 0) -> object:
    """``value`` as rank ``source`` has it, on every rank (pickled; a small object)."""
    import torch.distributed as dist
    if not (dist.is_available() and dist.is_initialized()):
        return value
    box = [value]
    dist.broadcast_object_list(box, src=source)
    return box[0]
