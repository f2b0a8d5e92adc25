"""Planes ``n . x + d = 0``: batched weighted PCA fit, residuals, tangent bases.

Shapes: ``points (..., N, 3)`` metres in the camera frame, ``weights``/``mask (..., N)``. All closed
forms are differentiable (``torch.linalg.eigh``; gradients are well defined while the two smallest
eigenvalues of the scatter differ, i.e. for non-degenerate point sets).
"""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["weighted_mean", "weighted_scatter", "fit_plane", "plane_residuals", "tangent_basis", "orient_towards_camera"]


def _w(points: Tensor, weights: Tensor | None, mask: Tensor | None) -> Tensor:
    w = torch.ones(points.shape[:-1], dtype=points.dtype, device=points.device) if weights is None else weights.to(points.dtype)
    if mask is not None:
        w = w * mask.to(points.dtype)
    return w


def weighted_mean(points: Tensor, weights: Tensor | None = None, mask: Tensor | None = None) -> Tensor:
    """Weighted centroid ``(..., 3)`` of ``points (..., N, 3)`` (0 where the weights sum to 0)."""
    w = _w(points, weights, mask)
    return (w[..., None] * points).sum(-2) / w.sum(-1, keepdim=True).clamp_min(1e-30)


def weighted_scatter(points: Tensor, weights: Tensor | None = None, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Centroid ``(..., 3)`` and weighted covariance ``(..., 3, 3)`` (normalised by the weight sum)."""
    w = _w(points, weights, mask)
    c = (w[..., None] * points).sum(-2) / w.sum(-1, keepdim=True).clamp_min(1e-30)
    q = (points - c[..., None, :]) * w[..., None].sqrt()
    C = q.transpose(-1, -2) @ q / w.sum(-1).clamp_min(1e-30)[..., None, None]
    return c, C


def orient_towards_camera(normal: Tensor, point: Tensor) -> Tensor:
    """Flip ``normal (..., 3)`` so that ``normal . point <= 0`` (it faces the camera at the origin)."""
    s = torch.where((normal * point).sum(-1, keepdim=True) > 0, -1.0, 1.0).to(normal.dtype)
    return normal * s


def fit_plane(
    points: Tensor, weights: Tensor | None = None, mask: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Weighted total-least-squares plane (PCA) of each point set.

    Args:
        points: ``(..., N, 3)`` metres.
        weights: optional ``(..., N)`` non-negative weights.
        mask: optional ``(..., N)`` bool (padding = False).

    Returns:
        ``normal (..., 3)`` unit, towards the camera; ``d (...)`` metres with ``n . x + d = 0``;
        ``eigvals (..., 3)`` ascending eigenvalues of the weighted covariance (m^2), for
        degeneracy tests (``eigvals[..., 1] / eigvals[..., 2]`` tiny = collinear points).
    """
    c, C = weighted_scatter(points, weights, mask)
    # a tiny isotropic jitter keeps eigh's backward finite for exactly degenerate inputs
    eye = torch.eye(3, dtype=C.dtype, device=C.device)
    ev, V = torch.linalg.eigh(C + eye * 1e-18)
    n = orient_towards_camera(V[..., :, 0], c)
    d = -(n * c).sum(-1)
    return n, d, ev


def plane_residuals(points: Tensor, normal: Tensor, d: Tensor) -> Tensor:
    """Signed point-to-plane distances ``n . x + d``: ``(..., N)`` metres."""
    return (points * normal[..., None, :]).sum(-1) + d[..., None]


def tangent_basis(v: Tensor) -> Tensor:
    """Two unit vectors orthogonal to the unit vector ``v (..., 3)`` and to each other: ``(..., 3, 2)``.

    Chosen smoothly away from the branch switch (helper axis = the coordinate axis least aligned
    with ``v``). Used for manifold (tangent-space) updates of unit vectors.
    """
    a = v.detach().abs()
    idx = a.argmin(-1)
    e = torch.zeros_like(v).scatter_(-1, idx[..., None], 1.0)
    b1 = torch.linalg.cross(v, e)
    b1 = b1 / b1.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    b2 = torch.linalg.cross(v, b1)
    return torch.stack([b1, b2], -1)
