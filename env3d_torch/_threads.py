"""One context manager for temporarily setting torch's intra-op thread count.

On a small shared CPU one thread is often fastest for the many small ops of a stage; every stage
takes a ``num_threads`` argument and runs its body under :func:`torch_threads`.
"""
from __future__ import annotations

import contextlib

import torch

from ._checks import check_int

__all__ = ["torch_threads"]


@contextlib.contextmanager
def torch_threads(n: int | None):
    """Run the body with ``n`` torch intra-op threads, restored afterwards.

    ``None`` or ``0`` leaves the setting as it is; otherwise ``n`` must be an int >= 1.
    """
    if n is None or (not isinstance(n, bool) and n == 0):
        yield
        return
    n = check_int(n, "num_threads", 1)
    old = torch.get_num_threads()
    if old == n:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)
