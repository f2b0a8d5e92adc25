"""Rigid-transform helpers: weighted Arun/Umeyama fit, SO(3)/SE(3) exponentials, the result record.

All functions are batched over a leading ``B`` dimension, follow the input's dtype/device and
keep the autograd graph (checked with ``torch.autograd.gradcheck`` in float64).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

from .._checks import check_float, check_shape

__all__ = ["rigid_fit", "so3_exp", "se3_exp", "skew", "pose_delta", "RegistrationResult"]


@dataclass
class RegistrationResult:
    """Result of registering ``B`` frame pairs.

    Attributes:
        T_ab: ``(B, 4, 4)`` transform mapping points of frame b (current) into frame a (previous).
        n_info: ``(B,)`` int64 number of points used (FRIR: information points ``|I^A|+|I^B|``;
            ICP: valid source points at the finest level).
        n_corr: ``(B,)`` int64 number of correspondences in the last iteration.
        iterations: ``(B,)`` int64 iterations run (until convergence).
        converged: ``(B,)`` bool, the last update was below ``eps``.
        degenerate: ``(B,)`` bool, too little structure; ``T_ab`` is then the initial guess
            (identity without one), never an unconstrained solve.
        rmse: ``(B,)`` float, root-mean-square residual of the last iteration's correspondences
            (metres; point-to-point for FRIR, point-to-plane for ICP); 0 when there are none.
    """

    T_ab: Tensor
    n_info: Tensor
    n_corr: Tensor
    iterations: Tensor
    converged: Tensor
    degenerate: Tensor
    rmse: Tensor

    def __len__(self) -> int:
        return int(self.T_ab.shape[0])

    def __getitem__(self, idx) -> "RegistrationResult":
        """Index/slice the batch (keeps tensors batched: an int gives a batch of one)."""
        if isinstance(idx, int):
            idx = slice(idx, idx + 1 if idx != -1 else None)
        return RegistrationResult(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    @staticmethod
    def cat(results: "list[RegistrationResult]") -> "RegistrationResult":
        return RegistrationResult(**{f.name: torch.cat([getattr(r, f.name) for r in results]) for f in fields(RegistrationResult)})


def skew(v: Tensor) -> Tensor:
    """``(..., 3)`` -> ``(..., 3, 3)`` cross-product matrices ``[v]_x``."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v.unbind(-1)
    return torch.stack([torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1), torch.stack([-y, x, z], -1)], -2)


def so3_exp(omega: Tensor) -> Tensor:
    """Rodrigues' formula. ``omega``: ``(..., 3)`` axis-angle (radians) -> ``(..., 3, 3)`` rotation.

    Uses Taylor expansions below ``1e-4`` rad so it is smooth (and differentiable) at zero.
    """
    th2 = (omega * omega).sum(-1, keepdim=True)[..., None]  # (...,1,1)
    th = th2.clamp_min(1e-30).sqrt()
    small = th2 < 1e-8
    A = torch.where(small, 1 - th2 / 6, torch.sin(th) / th)
    Bc = torch.where(small, 0.5 - th2 / 24, (1 - torch.cos(th)) / th2.clamp_min(1e-30))
    Kx = skew(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand_as(Kx)
    return eye + A * Kx + Bc * (Kx @ Kx)


def se3_exp(xi: Tensor) -> Tensor:
    """``xi = (omega, v)``: ``(B, 6)`` -> ``(B, 4, 4)`` ``[[exp(omega), v], [0, 1]]``.

    This is the left-increment parametrisation used by the Gauss-Newton solvers (first order
    equal to the SE(3) exponential; exact enough for the small per-iteration steps).
    """
    B = xi.shape[0]
    T = torch.zeros(B, 4, 4, dtype=xi.dtype, device=xi.device)
    T[:, :3, :3] = so3_exp(xi[:, :3])
    T[:, :3, 3] = xi[:, 3:]
    T[:, 3, 3] = 1
    return T


def pose_delta(T1: Tensor, T2: Tensor) -> tuple[Tensor, Tensor]:
    """Rotation angle (rad) and translation norm (m) of ``T1^-1 T2`` for ``(B,4,4)`` poses."""
    R = T1[:, :3, :3].transpose(1, 2) @ T2[:, :3, :3]
    t = (T1[:, :3, :3].transpose(1, 2) @ (T2[:, :3, 3:] - T1[:, :3, 3:]))[..., 0]
    c = ((R.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)
    return torch.arccos(c), t.norm(dim=-1)


def rigid_fit(a: Tensor, b: Tensor, weights: Tensor | None = None, mask: Tensor | None = None) -> Tensor:
    """Weighted least-squares rigid transform (Arun et al. 1987 / Umeyama 1991) mapping ``b`` onto ``a``.

    Minimises ``sum_i w_i ||R b_i + t - a_i||^2`` over rotations ``R`` (reflections guarded) and
    translations ``t``: weighted centroids ``a_bar, b_bar``, ``H = sum w (b - b_bar)(a - a_bar)^T
    = U S V^T``, ``R = V diag(1, 1, det(V U^T)) U^T``, ``t = a_bar - R b_bar``.

    Args:
        a: ``(B, N, 3)`` target points (metres).
        b: ``(B, N, 3)`` source points, ``b[:, i]`` corresponding to ``a[:, i]``.
        weights: optional ``(B, N)`` non-negative weights (default 1).
        mask: optional ``(B, N)`` bool; False entries are ignored.

    Returns:
        ``(B, 4, 4)`` transform ``T`` with ``a ~ T b``. Pairs with total weight 0 give the
        identity; with fewer than 3 non-collinear points the rotation is not unique (the SVD
        picks one). Differentiable w.r.t. ``a``, ``b`` and ``weights`` (distinct singular values).
    """
    check_float(a, "a")
    check_shape(a, "a", (None, None, 3))
    check_float(b, "b")
    check_shape(b, "b", tuple(a.shape))
    B, N, _ = a.shape
    w = torch.ones(B, N, dtype=a.dtype, device=a.device) if weights is None else weights
    check_float(w, "weights")
    check_shape(w, "weights", (B, N))
    if mask is not None:
        check_shape(mask, "mask", (B, N))
        if mask.dtype != torch.bool:
            raise TypeError(f"mask must be a bool tensor, got {mask.dtype}")
        w = torch.where(mask, w, torch.zeros((), dtype=w.dtype, device=w.device))
    if weights is not None and bool((weights.detach() < 0).any()):
        raise ValueError("weights must be non-negative")
    w = w.to(a.dtype)
    ws = w.sum(1)  # (B,)
    ok = ws > 0
    wn = w / torch.where(ok, ws, torch.ones_like(ws))[:, None]
    ab = (wn[..., None] * a).sum(1)  # (B,3)
    bb = (wn[..., None] * b).sum(1)
    ac = a - ab[:, None]
    bc = b - bb[:, None]
    H = (bc * wn[..., None]).transpose(1, 2) @ ac  # (B,3,3)
    U, S, Vh = torch.linalg.svd(H)
    V = Vh.transpose(1, 2)
    d = torch.sign(torch.linalg.det(V @ U.transpose(1, 2)).detach())
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.ones(B, 3, dtype=a.dtype, device=a.device)
    D = torch.cat([D[:, :2], d[:, None]], 1)
    R = V @ (D[..., None] * U.transpose(1, 2))
    t = ab - (R @ bb[..., None])[..., 0]
    eye = torch.eye(3, dtype=a.dtype, device=a.device).expand(B, 3, 3)
    R = torch.where(ok[:, None, None], R, eye)
    t = torch.where(ok[:, None], t, torch.zeros_like(t))
    T = torch.cat([torch.cat([R, t[..., None]], 2), torch.tensor([0, 0, 0, 1], dtype=a.dtype, device=a.device).expand(B, 1, 4)], 1)
    return T
