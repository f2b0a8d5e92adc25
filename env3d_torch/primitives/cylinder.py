"""Cylinders ``{axis, origin, radius, height}``: batched closed-form fits and residuals.

A cylinder is the set of points at distance ``radius`` from the line ``origin + t * axis``
(``axis`` unit). ``height (..., 2)`` holds min/max of ``(x - origin) . axis`` over the segment.

Closed forms (differentiable, batched over leading dimensions, padded with ``mask``):

* :func:`cylinder_axis_from_normals` - the axis is the eigenvector of the smallest eigenvalue of
  ``sum w n n^T`` (the normals of a cylinder are all perpendicular to its axis), SPEC 4.6 step 6;
* :func:`fit_circle` - algebraic (Kasa) circle fit ``x^2 + y^2 + D x + E y + F = 0`` by weighted
  linear least squares;
* :func:`fit_cylinder` - both together: points projected along the axis, circle fit in the plane.
  Cheap and good for initialisation, but biased on partially seen, noisy cylinders (the Kasa fit
  shrinks the radius of a short arc); :func:`env3d_torch.primitives.refine.refine_primitives`
  removes that bias by geometric fitting.
"""
from __future__ import annotations

import torch
from torch import Tensor

from .plane import _w, tangent_basis, weighted_mean

__all__ = ["cylinder_axis_from_normals", "fit_circle", "fit_cylinder", "cylinder_residuals", "angular_coverage"]


def cylinder_axis_from_normals(normals: Tensor, weights: Tensor | None = None, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Axis ``(..., 3)`` (unit) from surface normals ``(..., N, 3)``, and the ascending eigenvalues
    ``(..., 3)`` of the normalised scatter ``sum w n n^T / sum w`` (``ev[0]`` ~ 0 for a cylinder)."""
    w = _w(normals, weights, mask)
    M = (normals * w[..., None]).transpose(-1, -2) @ normals / w.sum(-1).clamp_min(1e-30)[..., None, None]
    ev, V = torch.linalg.eigh(M + torch.eye(3, dtype=M.dtype, device=M.device) * 1e-18)
    return V[..., :, 0], ev


def fit_circle(xy: Tensor, weights: Tensor | None = None, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Algebraic (Kasa) circle fit.

    Args:
        xy: ``(..., N, 2)`` 2-D points (metres); centre them first for conditioning.
        weights, mask: optional ``(..., N)``.

    Returns:
        ``center (..., 2)`` and ``radius (...)`` (metres).
    """
    w = _w(xy, weights, mask)
    x, y = xy[..., 0], xy[..., 1]
    A = torch.stack([x, y, torch.ones_like(x)], -1)  # (..., N, 3)
    b = -(x * x + y * y)
    Aw = A * w[..., None]
    M = Aw.transpose(-1, -2) @ A
    rhs = (Aw * b[..., None]).sum(-2)
    tr = M.diagonal(dim1=-2, dim2=-1).sum(-1).clamp_min(1e-30)
    M = M + torch.eye(3, dtype=M.dtype, device=M.device) * (tr * 10 * torch.finfo(M.dtype).eps)[..., None, None]
    sol = torch.linalg.solve(M, rhs[..., None])[..., 0]
    D, E, F = sol.unbind(-1)
    center = torch.stack([-D / 2, -E / 2], -1)
    r2 = (D * D + E * E) / 4 - F
    radius = torch.sqrt(r2.clamp_min(0) + 1e-30)
    return center, radius


def cylinder_residuals(points: Tensor, axis: Tensor, origin: Tensor, radius: Tensor, eps: float = 1e-10) -> Tensor:
    """Signed distances ``||(I - a a^T)(x - o)|| - r`` of ``points (..., N, 3)``: ``(..., N)`` metres."""
    p = points - origin[..., None, :]
    t = (p * axis[..., None, :]).sum(-1, keepdim=True)
    q = p - t * axis[..., None, :]
    return torch.sqrt((q * q).sum(-1) + eps * eps) - radius[..., None]


def arc_angles(points: Tensor, axis: Tensor, origin: Tensor, mask: Tensor | None = None) -> Tensor:
    """Signed angles ``(..., N)`` (radians, in ``(-pi, pi]``) of ``points (..., N, 3)`` about the axis
    (need not be unit length) through ``origin``, measured from the mean direction of the points (of
    the ``mask`` ones when given). Not differentiable in a useful sense."""
    B = tangent_basis(axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-30))
    p = points - origin[..., None, :]
    uv = p @ B  # (..., N, 2)
    uv = uv / uv.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    m = mask if mask is not None else torch.ones(points.shape[:-1], dtype=torch.bool, device=points.device)
    mean = (uv * m[..., None].to(uv.dtype)).sum(-2)
    mean = mean / mean.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    cosv = (uv * mean[..., None, :]).sum(-1)
    sinv = uv[..., 0] * mean[..., None, 1] - uv[..., 1] * mean[..., None, 0]
    return torch.atan2(sinv, cosv)


def angular_coverage(points: Tensor, axis: Tensor, origin: Tensor, mask: Tensor | None = None,
                     trim: float = 0.0) -> Tensor:
    """Angle ``(...)`` (radians, in ``[0, 2 pi]``) of the arc the points span around the axis.

    Measured from the mean direction: ``max - min`` of the signed angles to it (a full ring gives
    ~ ``2 pi``); with ``trim > 0`` the range between the ``trim`` and ``1 - trim`` quantiles
    instead (robust to a few stray points). The axis need not be unit length. Not differentiable
    in a useful sense; for degeneracy tests.
    """
    if not 0.0 <= float(trim) < 0.5:
        raise ValueError(f"trim must lie in [0, 0.5), got {trim}")
    m = mask if mask is not None else torch.ones(points.shape[:-1], dtype=torch.bool, device=points.device)
    ang = arc_angles(points, axis, origin, mask)
    if trim > 0 and ang.shape[-1] == 0:  # no points: no arc (as without trim)
        return ang.new_zeros(ang.shape[:-1])
    if trim > 0 and mask is None:  # both quantiles in one call
        q = torch.quantile(ang, torch.tensor([trim, 1.0 - trim], dtype=ang.dtype, device=ang.device), dim=-1)
        return (q[1] - q[0]).clamp_min(0)
    if trim > 0:  # quantiles of the masked angles (NaN = not in the mask)
        am = torch.where(m, ang, torch.full_like(ang, float("nan")))
        span = torch.nanquantile(am, 1.0 - trim, dim=-1) - torch.nanquantile(am, trim, dim=-1)
        return torch.where(m.any(-1), span.clamp_min(0), torch.zeros_like(span))
    big = torch.full_like(ang, 10.0)
    amax = torch.where(m, ang, -big).amax(-1)
    amin = torch.where(m, ang, big).amin(-1)
    return (amax - amin).clamp_min(0) * m.any(-1).to(ang.dtype)


def fit_cylinder(
    points: Tensor,
    weights: Tensor | None = None,
    mask: Tensor | None = None,
    normals: Tensor | None = None,
    axis: Tensor | None = None,
) -> dict:
    """Closed-form cylinder fit of each point set.

    Args:
        points: ``(..., N, 3)`` metres.
        weights, mask: optional ``(..., N)``.
        normals: optional ``(..., N, 3)`` point normals; the axis comes from their scatter.
        axis: optional ``(..., 3)`` known axis (takes precedence over ``normals``). Without both,
            the axis is the principal direction of the points (only right for long cylinders).

    Returns:
        ``{"axis": (..., 3), "origin": (..., 3), "radius": (...), "height": (..., 2)}``; the origin
        is the point of the axis closest to the weighted centroid, heights relative to it.
    """
    c = weighted_mean(points, weights, mask)
    if axis is None:
        if normals is not None:
            axis, _ = cylinder_axis_from_normals(normals, weights, mask)
        else:
            from .plane import weighted_scatter

            _, C = weighted_scatter(points, weights, mask)
            axis = torch.linalg.eigh(C)[1][..., :, 2]
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    B = tangent_basis(axis)
    p = points - c[..., None, :]
    center, radius = fit_circle(p @ B, weights, mask)
    origin = c + (B @ center[..., None])[..., 0]
    t = ((points - origin[..., None, :]) * axis[..., None, :]).sum(-1)
    m = torch.ones_like(t, dtype=torch.bool) if mask is None else mask
    big = torch.finfo(t.dtype).max
    hmin = torch.where(m, t, torch.full_like(t, big)).amin(-1)
    hmax = torch.where(m, t, torch.full_like(t, -big)).amax(-1)
    anym = m.any(-1)
    height = torch.stack([torch.where(anym, hmin, 0 * hmin), torch.where(anym, hmax, 0 * hmax)], -1)
    return {"axis": axis, "origin": origin, "radius": radius, "height": height}
