"""Input validation helpers: every public function raises a clear error naming the argument."""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor


def check_tensor(x, name: str) -> Tensor:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    return x


def check_float(x: Tensor, name: str) -> Tensor:
    check_tensor(x, name)
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating point tensor, got dtype {x.dtype}")
    return x


def check_shape(x: Tensor, name: str, shape: Sequence[int | None]) -> Tensor:
    """Check ``x.shape`` against ``shape`` where ``None`` matches any size."""
    check_tensor(x, name)
    want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
    if x.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, x.shape)):
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")
    return x


def check_depth(depth: Tensor, name: str = "depth") -> Tensor:
    """``depth`` must be a float ``(B, 1, H, W)`` tensor."""
    check_float(depth, name)
    check_shape(depth, name, (None, 1, None, None))
    return depth


def check_points(points: Tensor, name: str = "points") -> Tensor:
    check_float(points, name)
    check_shape(points, name, (None, 3, None, None))
    return points


def check_K(K: Tensor, name: str = "K", batch: int | None = None) -> Tensor:
    check_float(K, name)
    check_shape(K, name, (batch, 3, 3))
    if not torch.isfinite(K).all():
        raise ValueError(f"{name} must be finite")
    return K


def check_positive(value: float, name: str, allow_zero: bool = False) -> float:
    v = float(value)
    if not (v >= 0 if allow_zero else v > 0) or v != v:
        raise ValueError(f"{name} must be {'>= 0' if allow_zero else '> 0'}, got {value}")
    return v


def check_int(value, name: str, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        try:
            import numpy as np

            if isinstance(value, np.integer):
                value = int(value)
            else:
                raise TypeError
        except TypeError:
            raise TypeError(f"{name} must be an int, got {type(value).__name__}") from None
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return value
