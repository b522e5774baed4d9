"""The evaluation's place in a ``torchrun`` job: rank and world size, the process group, gathering results.

Without torchrun (``WORLD_SIZE`` unset or 1) everything here is a no-op for one process. Under torchrun each
process learns its ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK`` from the environment; :func:`setup` joins the
process group (gloo on CPU; nccl on CUDA, with the device ``cuda:LOCAL_RANK``) unless the caller already did,
and :func:`teardown` leaves it again when :func:`setup` joined it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch

__all__ = ["Place", "place_from_env", "setup", "all_gather", "teardown", "shard"]


@dataclass
class Place:
    """A process's place in the job: ``world_size`` processes, this one's ``rank`` and ``local_rank`` (on its
    machine), and whether :func:`setup` created the process group (and :func:`teardown` must destroy it)."""

    world_size: int = 1
    rank: int = 0
    local_rank: int = 0
    initialized_here: bool = False


def place_from_env() -> Place:
    """The place torchrun gives this process (one process of one when not under torchrun)."""
    ws = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if ws <= 1:
        return Place()
    return Place(ws, int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0")))


def setup(device: str) -> tuple[Place, str]:
    """Join the process group under torchrun; returns the process's place and the device it computes on
    (``device`` itself, or ``cuda:LOCAL_RANK`` for a CUDA device under torchrun)."""
    place = place_from_env()
    if place.world_size == 1:
        return place, device
    import torch.distributed as dist

    cuda = torch.device(device).type == "cuda"
    if cuda:
        device = f"cuda:{place.local_rank}"
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        kwargs = {"device_id": torch.device(device)} if cuda else {}
        dist.init_process_group("nccl" if cuda else "gloo", **kwargs)
        place.initialized_here = True
    return place, device


def shard(items: list[Any], place: Place) -> list[tuple[int, Any]]:
    """This process's share of ``items`` with their indices: those whose index ``i`` has
    ``i % world_size == rank`` (round robin, so the processes get sequences of mixed lengths)."""
    return [(i, x) for i, x in enumerate(items) if i % place.world_size == place.rank]


def all_gather(place: Place, obj: Any) -> list[Any]:
    """Every process's ``obj`` (picklable), in rank order, on every process (``[obj]`` for one process)."""
    if place.world_size == 1:
        return [obj]
    import torch.distributed as dist

    gathered: list[Any] = [None] * place.world_size
    dist.all_gather_object(gathered, obj)
    return gathered


def teardown(place: Place) -> None:
    """Wait for every process, then leave the process group if :func:`setup` joined it."""
    if not place.initialized_here:
        return
    import torch.distributed as dist

    try:
        dist.barrier()
    finally:
        dist.destroy_process_group()
