"""Ordered neighbourhood search on depth images (Algorithm 1, SPEC 4.1).

Neighbours are found in pixel space: a search mask of ``n_r`` square frames around the query
pixel, frames ``s_f`` pixels apart (Chebyshev distances ``s_f, 2 s_f, ... <= radius``), points
sampled every ``s_p`` pixels along each frame (frame coordinates that are multiples of ``s_p``,
plus the four corners). ``s_f = s_p = 1`` gives the full ``(2 radius + 1)^2`` window. The mask is
symmetric under the 90-degree rotations and mirrors of the pixel grid (so ``-o`` is in the mask
whenever ``o`` is). Neighbours whose depth differs from the query's by ``z_th`` or more are
dropped (the depth gate). The cost is ``O(K)`` tensor gathers per image (``K`` = mask size), no
Python loop over pixels.

Offsets are ``(du, dv)``: ``du`` along image columns (u, x right), ``dv`` along rows (v, y down).
"""
from __future__ import annotations

from functools import lru_cache

import torch

from ._threads import torch_threads
import torch.nn.functional as F
from torch import Tensor

from ._checks import check_int, check_points, check_positive, check_shape, check_tensor

__all__ = ["gated_shifts", "search_mask", "ordered_neighbors", "shifted", "pad_image"]


@lru_cache(maxsize=64)
def _mask_offsets(radius: int, s_f: int, s_p: int) -> tuple[tuple[int, int], ...]:
    out: list[tuple[int, int]] = []
    for d in range(s_f, radius + 1, s_f):
        pts = set()
        for t in range(-d, d + 1):
            if t % s_p == 0 or abs(t) == d:
                pts.update({(t, -d), (t, d), (-d, t), (d, t)})
        out.extend(sorted(pts, key=lambda o: (o[1], o[0])))
    return tuple(out)


def search_mask(radius: int = 3, s_f: int = 1, s_p: int = 1, device=None) -> Tensor:
    """The search mask ``M`` of Algorithm 1 as pixel offsets.

    Args:
        radius: pixel radius ``r`` (Chebyshev), ``>= 1``.
        s_f: frame step in pixels (distance between the square frames), ``>= 1``.
        s_p: point step in pixels along each frame, ``>= 1``.

    Returns:
        ``(K, 2)`` int64 offsets ``(du, dv)``, frame by frame from the inside out; the query pixel
        itself is not included. Raises ``ValueError`` when the mask would be empty
        (``s_f > radius``).
    """
    radius = check_int(radius, "radius", 1)
    s_f = check_int(s_f, "s_f", 1)
    s_p = check_int(s_p, "s_p", 1)
    if s_f > radius:
        raise ValueError(f"s_f must be <= radius (got s_f={s_f}, radius={radius}): the mask would be empty")
    return torch.tensor(_mask_offsets(radius, s_f, s_p), dtype=torch.int64, device=device).view(-1, 2)


def pad_image(x: Tensor, r: int, value: float = 0.0) -> Tensor:
    """Constant-pad the last two dims of ``(B, C, H, W)`` by ``r`` on every side."""
    if x.dtype == torch.bool:
        return F.pad(x.to(torch.uint8), (r, r, r, r), value=int(value)).bool()
    return F.pad(x, (r, r, r, r), value=value)


def shifted(xp: Tensor, r: int, du: int, dv: int, H: int, W: int) -> Tensor:
    """View of a padded image ``xp`` (padded by ``r``) shifted so that pixel ``(v, u)`` of the
    result holds the original value at ``(v + dv, u + du)`` (padding outside the image)."""
    return xp[..., r + dv : r + dv + H, r + du : r + du + W]


def gated_shifts(points: Tensor, valid: Tensor, offsets, r: int, z_th: float):
    """Yield ``(du, dv, q, g)`` for every mask offset: ``q`` ``(B,3,H,W)`` the neighbour points at
    ``(v + dv, u + du)`` (0 outside the image, a view that keeps the autograd graph) and ``g``
    ``(B,1,H,W)`` bool: the neighbour exists, is valid and passes the depth gate
    ``|z_q - z_p| < z_th`` (the validity of ``p`` itself is not included). ``r`` must be at least
    the largest ``|du|, |dv|``."""
    B, _, H, W = points.shape
    Pp = pad_image(points, r)
    Vp = pad_image(valid, r)
    z = points[:, 2:3]
    for du, dv in offsets:
        q = shifted(Pp, r, du, dv, H, W)
        yield du, dv, q, shifted(Vp, r, du, dv, H, W) & ((q[:, 2:3] - z).abs() < z_th)


_threads = torch_threads  # shared context manager (env3d_torch/_threads.py)


def _check_valid(valid, points: Tensor) -> Tensor:
    B, _, H, W = points.shape
    if valid is None:
        return points[:, 2:3] > 0
    check_tensor(valid, "valid")
    if valid.dtype != torch.bool:
        raise TypeError(f"valid must be a bool tensor, got {valid.dtype}")
    check_shape(valid, "valid", (B, 1, H, W))
    return valid & (points[:, 2:3] > 0)


def ordered_neighbors(
    points: Tensor,
    valid: Tensor | None = None,
    radius: int = 3,
    s_f: int = 1,
    s_p: int = 1,
    z_th: float = 0.05,
    num_threads: int | None = 1,
) -> tuple[Tensor, Tensor, Tensor]:
    """Gather the ordered neighbourhood of every pixel (Algorithm 1).

    Args:
        points: ``(B, 3, H, W)`` camera-frame points, metres (``z > 0`` where valid).
        valid: optional ``(B, 1, H, W)`` bool (default ``points.z > 0``).
        radius: search radius ``r`` in pixels.
        s_f: frame step in pixels.
        s_p: point step in pixels along a frame.
        z_th: depth gate in metres: neighbour ``q`` of ``p`` is kept only if
            ``|z_q - z_p| < z_th``.
        num_threads: torch threads during the call (restored afterwards; ``None``: leave as is).

    Returns:
        ``offsets`` ``(K, 2)`` int64 ``(du, dv)``; ``values`` ``(B, K, 3, H, W)`` neighbour points
        (0 outside the image); ``nvalid`` ``(B, K, 1, H, W)`` bool: the neighbour exists, is valid,
        passes the depth gate and the query pixel itself is valid.
        ``values`` keeps the autograd graph to ``points``.
    """
    with _threads(num_threads):
        check_points(points)
        valid = _check_valid(valid, points)
        z_th = check_positive(z_th, "z_th")
        offs = search_mask(radius, s_f, s_p)
        vals, nv = [], []
        for _, _, q, g in gated_shifts(points, valid, offs.tolist(), int(radius), z_th):
            vals.append(q)
            nv.append(g & valid)
        return offs.to(points.device), torch.stack(vals, 1), torch.stack(nv, 1)
