"""Cell-grid statistics for GRG: per-cell point moments, plane PCA and a data-driven noise level.

The image is cut into ``cell x cell`` pixel blocks (CAPE / PEAC style). Every block keeps its
pixel count, centroid and centred scatter matrix; a batched 3x3 eigen-decomposition gives the
cell plane (normal = smallest-eigenvalue eigenvector) and its RMS residual. These are the nodes of
the coarse stage of the parallel GRG formulation (see :mod:`env3d_torch.segmentation.grg`).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["CellStats", "cell_stats", "sigma_model", "box_moments"]


def sigma_model(z: Tensor, sigma_a: float, sigma_0: float) -> Tensor:
    """Structured-light depth noise bound ``sigma(z) = sigma_0 + sigma_a z^2`` (metres)."""
    return sigma_0 + sigma_a * z * z


@dataclass
class CellStats:
    """Per-cell statistics, all ``(B, Hc, Wc, ...)`` float64 (``n`` float64 counts).

    Attributes:
        n: pixel counts; mu: ``(...,3)`` centroids; cov: ``(...,3,3)`` centred scatter / n;
        normal: ``(...,3)`` plane normal towards the camera; rms: RMS plane residual (m);
        lam: ``(...,3)`` eigenvalues ascending; ok: enough valid pixels.
    """

    n: Tensor
    mu: Tensor
    cov: Tensor
    normal: Tensor
    rms: Tensor
    lam: Tensor
    ok: Tensor
    cell: int


def _pad(x: Tensor, cell: int) -> Tensor:
    H, W = x.shape[-2:]
    ph, pw = (-H) % cell, (-W) % cell
    if ph or pw:
        x = F.pad(x, (0, pw, 0, ph))
    return x


def cell_stats(points: Tensor, valid: Tensor, cell: int, min_fill: float = 0.75) -> CellStats:
    """Moments and plane PCA of ``cell x cell`` blocks.

    Args:
        points: ``(B, 3, H, W)`` camera-frame points (m).
        valid: ``(B, 1, H, W)`` bool.
        cell: block size in pixels.
        min_fill: minimum share of valid pixels for a block to count.
    """
    P = _pad(points.detach(), cell)
    V = _pad(valid.to(P.dtype), cell)
    B, _, Hp, Wp = P.shape
    Hc, Wc = Hp // cell, Wp // cell
    Pr = P.view(B, 3, Hc, cell, Wc, cell)
    Vr = V.view(B, 1, Hc, cell, Wc, cell)
    nf = Vr.sum(dim=(3, 5))[:, 0]  # (B,Hc,Wc)
    s1 = Pr.sum(dim=(3, 5))  # (B,3,Hc,Wc)
    mu_f = s1 / nf.clamp_min(1)[:, None]
    D = (Pr - mu_f[:, :, :, None, :, None]) * Vr  # centred in the input dtype (stable)
    Dm = D.permute(0, 2, 4, 1, 3, 5).reshape(B, Hc, Wc, 3, cell * cell)
    n = nf.to(torch.float64)
    mu = mu_f.to(torch.float64)
    cov = (Dm @ Dm.transpose(-1, -2)).to(torch.float64) / n.clamp_min(1)[..., None, None]
    ok = n >= min_fill * cell * cell
    eye = torch.eye(3, dtype=cov.dtype, device=cov.device)
    cov_safe = torch.where(ok[..., None, None], cov, eye)
    lam, vec = torch.linalg.eigh(cov_safe)
    nrm = vec[..., 0]
    mu_c = mu.permute(0, 2, 3, 1)
    sgn = torch.where((nrm * mu_c).sum(-1, keepdim=True) > 0, -1.0, 1.0)
    nrm = nrm * sgn
    rms = lam[..., 0].clamp_min(0).sqrt()
    return CellStats(n=n, mu=mu_c, cov=cov, normal=nrm, rms=rms, lam=lam, ok=ok, cell=cell)


def box_moments(st: CellStats) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of the 3x3 cell neighbourhood of each cell (only ``ok`` cells contribute).

    Returns ``n (B,Hc,Wc)``, ``mu (B,Hc,Wc,3)``, ``cov (B,Hc,Wc,3,3)`` of the union.
    """
    w = st.n * st.ok
    mu = st.mu
    # raw second moments relative to each cell's own centroid are not shift invariant; use the
    # parallel-axis form relative to a common local origin (the centre cell's centroid).
    B, Hc, Wc = w.shape
    S0 = w
    S1 = mu * w[..., None]
    S2 = (st.cov + mu[..., :, None] * mu[..., None, :]) * w[..., None, None]
    stack = torch.cat([S0[..., None], S1, S2.reshape(B, Hc, Wc, 9)], -1).permute(0, 3, 1, 2)
    pooled = F.avg_pool2d(stack, 3, stride=1, padding=1, count_include_pad=True) * 9.0
    pooled = pooled.permute(0, 2, 3, 1)
    n = pooled[..., 0]
    m = pooled[..., 1:4] / n.clamp_min(1e-12)[..., None]
    c = pooled[..., 4:].reshape(B, Hc, Wc, 3, 3) / n.clamp_min(1e-12)[..., None, None] - m[..., :, None] * m[..., None, :]
    return n, m, c
