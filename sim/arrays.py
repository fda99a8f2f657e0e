"""The two array libraries the physics runs on: numpy for one vehicle, torch for batches."""

from __future__ import annotations

from types import ModuleType
from typing import Any, TypeVar

import numpy as np
import torch

Array = TypeVar("Array", np.ndarray, torch.Tensor)


def namespace(x: Any) -> ModuleType:
    """torch for tensors, numpy for everything else (floats, lists, ndarrays)."""
    return torch if isinstance(x, torch.Tensor) else np


def as_array(x: Any) -> np.ndarray | torch.Tensor:
    """Tensors pass through; scalars and sequences become float64 ndarrays."""
    return x if isinstance(x, torch.Tensor) else np.asarray(x, dtype=np.float64)


def eye_bool(k: int, like: Any) -> np.ndarray | torch.Tensor:
    """A k×k boolean identity in the namespace (and on the device) of `like`."""
    if isinstance(like, torch.Tensor):
        return torch.eye(k, dtype=torch.bool, device=like.device)
    return np.eye(k, dtype=bool)


def empty(shape: tuple[int, ...], like: Any) -> np.ndarray | torch.Tensor:
    """An uninitialised array of `shape` with the dtype (and device) of `like`."""
    if isinstance(like, torch.Tensor):
        return like.new_empty(shape)
    return np.empty(shape, dtype=np.result_type(like, np.float32))


def sum_over_agents(x: Any) -> Any:
    """Sum over axis -2 (the K agents) as K − 1 additions: K is small, and torch's reduction
    over a short middle axis costs several times more than the additions."""
    total = x[..., 0, :]
    for k in range(1, x.shape[-2]):
        total = total + x[..., k, :]
    return total
