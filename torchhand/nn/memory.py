"""Graph memory: the bytes autograd saves for backward while a function runs (the memory a backward mode costs).

Counted exactly with :func:`torch.autograd.graph.saved_tensors_hooks` (each saved tensor's storage once), so the
figure does not depend on the allocator or on other processes, on any device.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

__all__ = ["saved_tensor_bytes"]


def saved_tensor_bytes(fn: Callable[[], Any]) -> tuple[Any, int]:
    """Run ``fn()`` and return its result and the bytes of the distinct tensor storages autograd saved for
    backward meanwhile (0 when nothing is recorded, e.g. under ``torch.no_grad``)."""
    seen: dict[tuple, int] = {}

    def pack(t: torch.Tensor):
        try:
            storage = t.untyped_storage()
            key = (storage.data_ptr(), t.device.type, storage.nbytes())
            seen.setdefault(key, storage.nbytes())
        except (RuntimeError, NotImplementedError):  # tensors without storage (sparse, nested, fake)
            seen.setdefault((id(t),), t.numel() * t.element_size())
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = fn()
    return out, sum(seen.values())
