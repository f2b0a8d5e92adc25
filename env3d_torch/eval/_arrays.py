"""Input coercion shared by the metric modules."""
from __future__ import annotations

from typing import Any

import numpy as np
import torch


def int_array(x: Any, name: str, what: str = "integer labels") -> np.ndarray:
    """NumPy int64 view of integer-valued ``x`` (NumPy array, tensor or sequence).

    Raises:
        TypeError: not array-like, boolean, or non-integer values (the message names ``name``).
    """
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    elif not isinstance(x, np.ndarray):
        try:
            x = np.asarray(x)
        except Exception:
            raise TypeError(f"{name} must be a NumPy array or torch.Tensor, got {type(x).__name__}") from None
    if x.dtype == bool or not (np.issubdtype(x.dtype, np.integer) or np.issubdtype(x.dtype, np.floating)):
        raise TypeError(f"{name} must hold {what}, got dtype {x.dtype}")
    if np.issubdtype(x.dtype, np.floating) and (~np.isfinite(x) | (x != np.round(x))).any():
        raise TypeError(f"{name} must hold {what} (got non-integer floats)")
    return x.astype(np.int64, copy=False)
