"""Seeded RANSAC circle fit with a least-squares (Gauss-Newton) refit, and a plane fit by PCA.

All functions are vectorised over hypotheses / points; the only loop is over a handful of
Gauss-Newton iterations.
"""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["fit_circle_kasa", "ransac_circle", "refine_circle", "fit_plane_pca"]


def fit_circle_kasa(xy: Tensor, w: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Algebraic (Kasa) circle fit. ``xy (..., N, 2)``, optional weights ``(..., N)``.

    Returns centre ``(..., 2)`` and radius ``(...)``. Differentiable.
    """
    x, y = xy[..., 0], xy[..., 1]
    A = torch.cat([xy, torch.ones_like(x)[..., None]], -1)
    b = x * x + y * y
    AW = A if w is None else A * w[..., None]
    AtA = AW.transpose(-1, -2) @ A
    Atb = (AW.transpose(-1, -2) @ b[..., None])[..., 0]
    eye = torch.eye(3, dtype=xy.dtype, device=xy.device)
    sol = torch.linalg.solve(AtA + 1e-12 * eye, Atb)
    c = sol[..., :2] / 2
    r = (sol[..., 2] + (c * c).sum(-1)).clamp_min(1e-18).sqrt()
    return c, r


def refine_circle(xy: Tensor, c: Tensor, r: Tensor, iters: int = 5, w: Tensor | None = None,
                  step_tol: float = 0.0) -> tuple[Tensor, Tensor]:
    """Geometric least-squares circle refit (Gauss-Newton on ``|xy - c| - r``). ``xy (N,2)``,
    centre ``c (2,)``, radius ``r ()``, optional weights ``w (N,)``. Stops early once a step is
    below ``step_tol`` (same units as ``xy``; 0 = always ``iters`` steps). Differentiable."""
    ones = torch.ones(xy.shape[0], 1, dtype=xy.dtype, device=xy.device)
    eye = 1e-12 * torch.eye(3, dtype=xy.dtype, device=xy.device)
    for _ in range(iters):
        d = xy - c
        rho = torch.linalg.vector_norm(d, dim=1).clamp_min(1e-12)
        A = torch.cat([d / rho[:, None], ones], 1)  # = -d res / d(c, r)
        AW = A if w is None else A * w[:, None]
        step = torch.linalg.solve(AW.T @ A + eye, AW.T @ (rho - r))  # Gauss-Newton: (c, r) += step
        c = c + step[:2]
        r = r + step[2]
        if step_tol > 0 and float(step.detach().abs().max()) < step_tol:
            break
    return c, r


def _dist(xy: Tensor, c: Tensor) -> Tensor:
    d = xy - c
    return (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]).sqrt()


def ransac_circle(
    xy: Tensor,
    tol: float,
    n_hyp: int = 32,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """RANSAC circle fit on ``xy (N, 2)`` (3-point hypotheses, scored by inlier count within ``tol``),
    then a Kasa + geometric least-squares refit on the inliers.

    Returns centre ``(2,)``, radius ``()`` and the inlier mask ``(N,)``.
    """
    N = xy.shape[0]
    dev = xy.device
    if N < 3:
        raise ValueError("ransac_circle needs at least 3 points")
    idx = torch.randint(0, N, (n_hyp, 3), generator=generator, device="cpu").to(dev)
    sel = torch.randint(0, N, (384,), generator=generator, device="cpu").to(dev) if N > 384 else None
    if dev.type == "cpu" and not xy.requires_grad and xy.dtype == torch.float64:
        from . import fits_jit

        if fits_jit.available():  # the same fit as one compiled loop (fits_jit.py)
            return fits_jit.ransac_circle_np(xy, idx, sel, tol)
    tri = xy.detach()[idx]  # (n_hyp,3,2)
    c, r = fit_circle_kasa(tri)
    sub = xy.detach()
    if sel is not None:
        sub = sub[sel]
    dx = sub[None, :, 0] - c[:, None, 0]
    dy = sub[None, :, 1] - c[:, None, 1]
    res = ((dx * dx + dy * dy).sqrt() - r[:, None]).abs()
    score = (res < tol).sum(-1).to(xy.dtype) - 1e-6 * r
    score = torch.where(torch.isfinite(score), score, torch.full_like(score, -1.0))
    best = int(score.argmax())
    c0, r0 = c[best], r[best]
    inl = (_dist(xy.detach(), c0) - r0).abs() < 2 * tol
    if int(inl.sum()) < 3:
        inl = torch.ones(N, dtype=torch.bool, device=dev)
    xi = xy[inl]
    ci, ri = fit_circle_kasa(xi)
    stol = 1e-4 * tol  # Gauss-Newton converges quadratically: stop at 1e-4 of the noise
    ci, ri = refine_circle(xi, ci, ri, iters=4, step_tol=stol)
    inl = (_dist(xy.detach(), ci.detach()) - ri.detach()).abs() < 2.5 * tol
    if int(inl.sum()) >= 3:
        ci, ri = refine_circle(xy[inl], ci, ri, iters=2, step_tol=stol)
    return ci, ri, inl


def fit_plane_pca(pts: Tensor, w: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Plane ``n . x + d = 0`` through ``pts (N, 3)`` by PCA; the normal points towards the origin
    (camera). Returns ``normal (3,)``, ``d ()``, centroid ``(3,)``, eigenvalues ``(3,)`` ascending.
    Differentiable (closed form)."""
    if w is None:
        c = pts.mean(0)
        D = pts - c
        C = D.T @ D / pts.shape[0]
    else:
        ws = w.sum().clamp_min(1e-12)
        c = (pts * w[:, None]).sum(0) / ws
        D = pts - c
        C = (D * w[:, None]).T @ D / ws
    lam, vec = torch.linalg.eigh(C)
    n = vec[:, 0]
    n = torch.where((n * c).sum() > 0, -n, n)
    d = -(n * c).sum()
    return n, d, c, lam
