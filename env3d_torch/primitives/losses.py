"""Robust losses, IRLS weights, robust scale and the structured-light noise model.

All functions are elementwise / reductions over the last dimension, batched over any leading
dimensions, and differentiable (except the integer bookkeeping of the masked median).
"""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "KINECT_SIGMA",
    "HUBER_K",
    "CAUCHY_C",
    "kinect_sigma",
    "robust_rho",
    "robust_weight",
    "masked_median",
    "mad_scale",
    "masked_mean",
]

#: Structured-light (Kinect v1) depth noise coefficient: ``sigma_z = 1.425e-3 * z**2`` (metres).
KINECT_SIGMA = 1.425e-3
#: Huber threshold (95 % efficiency under Gaussian noise), in units of the robust scale.
HUBER_K = 1.345
#: Cauchy threshold (95 % efficiency under Gaussian noise), in units of the robust scale.
CAUCHY_C = 2.3849


_CONST: dict = {}


def _c(v: float, ref: Tensor) -> Tensor:
    """``v`` as a cached 0-dim tensor of ``ref``'s dtype and device (an arithmetic op with a Python
    float costs about twice a tensor-tensor op in eager PyTorch on the CPU)."""
    key = (v, ref.dtype, ref.device)
    t = _CONST.get(key)
    if t is None:
        t = _CONST[key] = torch.tensor(v, dtype=ref.dtype, device=ref.device)
    return t


def kinect_sigma(z: Tensor, coeff: float = KINECT_SIGMA) -> Tensor:
    """Depth noise standard deviation of a structured-light sensor, ``coeff * z**2``.

    Args:
        z: depth (any shape), metres.
        coeff: metres per square metre (Kinect v1: ``1.425e-3``).

    Returns:
        sigma of the same shape, metres.
    """
    return coeff * z * z


def robust_rho(u: Tensor, loss: str = "huber", k: float | None = None) -> Tensor:
    """Robust loss ``rho(u)`` of normalised residuals ``u = r / sigma`` (dimensionless).

    ``"huber"``: ``u^2/2`` for ``|u| <= k`` else ``k |u| - k^2/2`` (``k = 1.345``);
    ``"cauchy"``: ``c^2/2 log(1 + (u/c)^2)`` (``c = 2.3849``); ``"l2"``: ``u^2/2``.
    """
    if loss == "huber":
        k = HUBER_K if k is None else k
        a = u.abs()
        c = a.clamp(max=k)  # c (a - c/2): a^2/2 below k, k a - k^2/2 above
        return c * torch.addcmul(a, c, _c(-0.5, u))
    if loss == "cauchy":
        c = CAUCHY_C if k is None else k
        return 0.5 * c * c * torch.log1p((u / c) ** 2)
    if loss == "l2":
        return 0.5 * u * u
    raise ValueError(f"loss must be 'huber', 'cauchy' or 'l2', got {loss!r}")


def robust_weight(u: Tensor, loss: str = "huber", k: float | None = None) -> Tensor:
    """IRLS weight ``w(u) = rho'(u) / u`` in ``(0, 1]`` for normalised residuals ``u``."""
    if loss == "huber":
        k = HUBER_K if k is None else k
        return torch.div(_c(float(k), u), u.abs().clamp_min(1e-30)).clamp(max=1.0)  # = 1 for |u| <= k, else k / |u|
    if loss == "cauchy":
        c = CAUCHY_C if k is None else k
        return 1.0 / (1.0 + (u / c) ** 2)
    if loss == "l2":
        return torch.ones_like(u)
    raise ValueError(f"loss must be 'huber', 'cauchy' or 'l2', got {loss!r}")


def masked_mean(x: Tensor, mask: Tensor, dim: int = -1, eps: float = 1e-12) -> Tensor:
    """Mean of ``x`` over ``dim`` where ``mask`` is true (0 where nothing is valid)."""
    m = mask.to(x.dtype)
    return (x * m).sum(dim) / m.sum(dim).clamp_min(eps)


def masked_median(x: Tensor, mask: Tensor) -> Tensor:
    """Median over the last dimension of the entries where ``mask`` is true.

    Args:
        x: ``(..., N)``.
        mask: ``(..., N)`` bool.

    Returns:
        ``(...)``; ``0`` where no entry is valid. (Lower median, as ``torch.nanmedian``.)
    """
    xm = torch.where(mask, x, torch.full_like(x, float("nan")))
    med = torch.nanmedian(xm, dim=-1).values
    return torch.nan_to_num(med, nan=0.0)


def mad_scale(r: Tensor, mask: Tensor, floor: float = 0.0) -> Tensor:
    """Robust scale ``1.4826 * median(|r|)`` over the last dimension (residuals centred at 0).

    Args:
        r: ``(..., N)`` residuals.
        mask: ``(..., N)`` bool.
        floor: lower bound of the result (avoids division by zero on noise-free data).

    Returns:
        ``(...)`` scale, same units as ``r``.
    """
    return masked_median(r.abs(), mask).mul(_c(1.4826, r)).clamp_min(floor)
