"""Differentiable robust refinement of the plane and cylinder segments of a segmentation.

:func:`refine_primitives` takes frames and their :class:`~env3d_torch.SegmentationResult` records,
gathers the points of every plane / cylinder segment of every frame into one padded tensor
``(S, N, 3)`` (deterministic subsample to ``max_points`` per segment), and runs a fixed number of
robust Levenberg-Marquardt steps (IRLS weights, Huber or Cauchy) on geometric residuals:

* plane ``n . x + d`` with ``n`` updated in its tangent plane and renormalised (2 + 1 dof); with
  ray residuals (the default) in inverse-depth parameters ``m = -n / d`` instead (``1/z = m . q``
  for the pixel ray ``q``): 3 free dof, one pass per iteration that builds the ``3 x 3``
  Gauss-Newton matrix from weighted moments of the rays (:func:`_plane_ray_irls`);
* cylinder ``||(I - a a^T)(x - o)|| - r`` with the axis ``a`` updated in its tangent plane,
  the origin moved perpendicular to the axis, and the radius (2 + 2 + 1 dof).

By default (``cos_min``) both residuals are taken along the viewing rays, in depth units
(observed depth minus the depth of the ray's intersection with the primitive): depth noise runs
along the rays, and the orthogonal fit of a partially seen cylinder under such noise biases the
radius low by 1-2 mm at Kinect noise levels. Residuals are normalised by a per-point noise model
(structured light: ``sigma_z ~ z^2``) times a robust per-segment scale (MAD of the normalised
residuals each iteration, capped at a multiple of the sensor's coefficient, or a fixed ``scale``).

Modes: ``"unrolled"`` keeps every step in the autograd graph (refined parameters are
differentiable w.r.t. depth and K through the unprojection); ``"implicit"`` solves without a graph
and then takes one differentiable Gauss-Newton step from the detached optimum, which gives the
implicit-function-theorem gradient ``d theta*/dx = -H^-1 d g/dx`` at the optimum (GN Hessian,
robust weights and scale held fixed) at the cost of one step.

Degenerate segments (fewer than ``min_points`` valid points, collinear points, a cylinder arc
below ``min_arc``, non-finite or implausible results) keep their input parameters and get
``extra["degenerate"] = True``; nothing is ever NaN.
"""
from __future__ import annotations

import time
from dataclasses import replace
from typing import Callable, Sequence

import torch
from torch import Tensor

from ..camera import pixel_rays, unproject
from ..frames import Frames
from ..types import SegmentationResult, Segment, SurfaceClass
from .._checks import check_int, check_positive
from .cylinder import angular_coverage, cylinder_residuals, fit_circle
from .losses import HUBER_K, KINECT_SIGMA, _c, mad_scale, masked_mean, robust_rho, robust_weight
from .plane import fit_plane, plane_residuals, tangent_basis, weighted_mean

__all__ = ["refine_primitives", "gather_segment_points", "refine_planes", "refine_cylinders", "primitive_residuals"]

_MODES = ("unrolled", "implicit")
_LOSSES = ("huber", "cauchy", "l2")
_SIGMA_MODELS = ("kinect", "constant")


# ----------------------------------------------------------------------------- point gathering
def gather_segment_points(
    points: Tensor,
    labels: Tensor,
    seg_frame: Tensor,
    seg_label: Tensor,
    max_points: int = 2048,
    seed: int = 0,
    valid: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Gather the points of many segments of many frames into one padded tensor.

    Args:
        points: ``(B, 3, H, W)`` camera-frame points (metres), differentiable.
        labels: ``(B, H, W)`` int64 segment ids (``-1`` = none).
        seg_frame: ``(S,)`` int64 frame index of each wanted segment.
        seg_label: ``(S,)`` int64 label id of each wanted segment.
        max_points: cap per segment; larger segments are subsampled with a fixed per-pixel random
            field drawn from ``seed`` (the same for every frame, so a batch gives exactly the
            selection of its frames run one by one).
        seed: seed of that field.
        valid: optional ``(B, 1, H, W)`` or ``(B, H, W)`` bool; invalid pixels are skipped.

    Returns:
        ``pts (S, N, 3)`` (zeros in the padding, graph kept), ``mask (S, N)`` bool,
        ``count (S,)`` int64 number of valid pixels of each segment (before subsampling),
        ``sidx (B*H*W,)`` int64 segment index of every pixel (flat ``b*H*W + v*W + u``; ``-1`` =
        none), for full-resolution statistics such as heights.
    """
    B, _, H, W = points.shape
    sel = _select_pixels(labels.to(points.device), seg_frame, seg_label, max_points, seed, valid)
    pix_k, slot, N, count, sidx1 = sel[:5]
    sidx = sidx1 - 1
    S = int(seg_frame.shape[0])
    # flat element index of (b, c, pixel) in points (B, 3, H*W): no full-frame copy, graph kept
    xyz = _fetch_points(points.reshape(B, 3, H * W), pix_k)
    pts = points.new_zeros(S * N, 3).index_copy(0, slot, xyz).view(S, N, 3)
    mask = torch.zeros(S * N, dtype=torch.bool, device=points.device).index_fill_(0, slot, True).view(S, N)
    return pts, mask, count, sidx


def _fetch_points(flat: Tensor, pix: Tensor) -> Tensor:
    """``(n, C)`` values of ``flat (B, C, P)`` at the flat pixel indices ``pix = b * P + p`` (index_select)."""
    B, C, P = flat.shape
    if C == 1:
        return flat.reshape(-1).index_select(0, pix)[:, None]
    base = pix if B == 1 else (pix // P) * (C * P) + pix % P
    if C == 3 and B == 1:
        return torch.stack([flat[0, 0].index_select(0, pix), flat[0, 1].index_select(0, pix), flat[0, 2].index_select(0, pix)], -1)
    fidx = base[:, None] + torch.arange(C, device=flat.device) * P
    return flat.reshape(-1).index_select(0, fidx.reshape(-1)).view(-1, C)


def _select_pixels(labels: Tensor, seg_frame: Tensor, seg_label: Tensor, max_points: int, seed: int,
                   valid: Tensor | None, all_from: int | None = None, need_sidx: bool = True):
    """Pixel selection of :func:`gather_segment_points` (integer work only).

    Returns ``pix (n,)`` flat pixel indices ``b*H*W + v*W + u`` of the selected points, their
    ``slot (n,)`` in the padded ``(S * N)`` layout (segment-major, raster order within), ``N``,
    ``count (S,)``, ``sidx1 (B*H*W,)`` (segment index + 1 of every pixel, 0 = none; ``None`` unless
    ``need_sidx``) and, with ``all_from``, ``(pix_all, seg_all)``: every pixel of the segments
    ``>= all_from`` (for full-resolution statistics), taken from the same full-frame pass.

    Full-frame work: one key image (``b * L + label + 1``, 0 = unlabelled or invalid; int32), one
    ``bincount`` of it, one lookup of the per-key keep probability, one comparison with the fixed
    random field and one ``nonzero``. Everything after that runs on the kept pixels only.
    """
    B, H, W = labels.shape
    dev = labels.device
    S = int(seg_frame.shape[0])
    if S == 0:
        e = torch.zeros(0, dtype=torch.long, device=dev)
        return e, e, 1, e, (torch.zeros(B * H * W, dtype=torch.long, device=dev) if need_sidx else None), (e, e)
    # one frame: key = label + 1, the number of keys follows from the bincount (no max pass)
    L = int(seg_label.max()) + 2 if B == 1 else int(max(int(labels.max()), int(seg_label.max()))) + 2
    kdt = torch.int32 if B * L < 2 ** 31 - 1 and labels.numel() < 2 ** 31 - 1 else torch.long
    key = labels.to(kdt) if B == 1 else labels.to(kdt) + (torch.arange(B, device=dev, dtype=kdt) * L).view(B, 1, 1)
    key = key.add_(1) if key is not labels else key + 1
    if valid is not None:
        key = key.mul_(valid.reshape(B, H, W).to(dev))
    key = key.reshape(-1)
    try:
        kcnt = torch.bincount(key, minlength=B * L)
    except RuntimeError:  # labels below -1: unlabelled
        key = key.clamp_min_(0)
        kcnt = torch.bincount(key, minlength=B * L)
    NK = int(kcnt.shape[0])  # >= B * L
    # key -> segment + 1 (0 = not wanted)
    skey = seg_frame.to(dev) * L + seg_label.to(dev) + 1
    table = torch.zeros(NK, dtype=torch.long, device=dev)
    table[skey] = torch.arange(1, S + 1, device=dev)
    count = kcnt.index_select(0, skey)
    # subsample: keep a pixel when a fixed per-pixel random value < p_s (~1.2 * max_points kept per
    # segment), then cap by rank; decided on the full image without listing all segment pixels
    field = _random_field(H * W, int(seed), dev)
    p_s = (1.2 * max_points / count.clamp_min(1).to(field.dtype)).clamp(max=1.0)
    p_key = torch.zeros(NK, dtype=field.dtype, device=dev)
    p_key[skey] = p_s
    if all_from is not None:
        p_all = p_key.clone()
        p_all[skey[all_from:]] = 2.0  # every pixel of these segments passes the full-frame test
    else:
        p_all = p_key
    fB = field if B == 1 else field.repeat(B)
    pix_k = torch.nonzero(fB < p_all.index_select(0, key)).squeeze(1)
    s_k = table.index_select(0, key.index_select(0, pix_k).long()) - 1
    if all_from is not None:
        isall = s_k >= all_from
        alls = torch.nonzero(isall).squeeze(1)
        pix_all, seg_all = pix_k.index_select(0, alls), s_k.index_select(0, alls) - all_from
        # the subsample of those segments: the same field test, on the kept pixels (the others pass it already)
        keep = field.index_select(0, pix_k if B == 1 else pix_k % (H * W)) < p_s.index_select(0, s_k)
        kk = torch.nonzero(keep).squeeze(1)
        pix_k, s_k = pix_k.index_select(0, kk), s_k.index_select(0, kk)
    else:
        pix_all = seg_all = None
    # stable sort by segment (raster order within each); narrow keys sort several times faster
    sdt = torch.uint8 if S < 256 else (torch.int16 if S < 32768 else torch.long)
    order = torch.sort(s_k.to(sdt), stable=True).indices
    pix_k, s_k = pix_k.index_select(0, order), s_k.index_select(0, order)
    kcount = torch.bincount(s_k, minlength=S)
    start = torch.cumsum(kcount, 0) - kcount
    rank = torch.arange(s_k.shape[0], device=dev) - start.index_select(0, s_k)
    sel = torch.nonzero(rank < max_points).squeeze(1)
    pix_k, s_k, rank = pix_k.index_select(0, sel), s_k.index_select(0, sel), rank.index_select(0, sel)
    N = max(int(min(max_points, int(kcount.max()) if kcount.numel() else 1)), 1)
    sidx1 = table.index_select(0, key.long()) if need_sidx else None
    return pix_k, s_k * N + rank, N, count, sidx1, (pix_all, seg_all)


_FIELD_CACHE: dict = {}
_ROWS_CACHE: list = []


def _rays_rows(rays: Tensor) -> Tensor:
    """``(B, 3, H, W)`` pixel rays as ``(B*H*W, 3)`` rows (a row gather per point is 2x faster than
    three channel gathers and a scatter). Remembered for the last ray tensor (by identity: the
    cached rays of :func:`~env3d_torch.camera.pixel_rays`); with a graph to ``K`` a fresh copy."""
    if rays.requires_grad:
        return rays.permute(0, 2, 3, 1).reshape(-1, 3)
    if _ROWS_CACHE and _ROWS_CACHE[0] is rays:
        return _ROWS_CACHE[1]
    rows = rays.permute(0, 2, 3, 1).reshape(-1, 3).contiguous()
    _ROWS_CACHE[:] = [rays, rows]
    return rows


def _random_field(n: int, seed: int, device) -> Tensor:
    """Fixed uniform field of ``n`` values in [0, 1) for ``seed`` (cached)."""
    key = (n, seed, str(device))
    f = _FIELD_CACHE.get(key)
    if f is None:
        g = torch.Generator(device="cpu").manual_seed(seed)
        f = torch.rand(n, generator=g, dtype=torch.float32).to(device)
        if len(_FIELD_CACHE) > 8:
            _FIELD_CACHE.clear()
        _FIELD_CACHE[key] = f
    return f


# ----------------------------------------------------------------------------- generic robust LM
def _sigma_rel(x: Tensor, sigma_model: str) -> Tensor:
    """Relative per-point residual std ``(S, N)``: ``z^2`` (kinect) or ``1`` (constant).

    Kept in the graph (the weights are a smooth function of the depth), so unrolled gradients
    and finite differences agree."""
    if sigma_model == "kinect":
        z = x[..., 2]
        return (z * z).clamp_min(1e-4)
    return torch.ones_like(x[..., 0]).detach()


def _robust_lm(
    theta: tuple,
    resjac: Callable,
    retract: Callable,
    x: Tensor,
    mask: Tensor,
    active: Tensor,
    *,
    iterations: int,
    loss: str,
    loss_k: float | None,
    scale: float | None,
    sigma_model: str,
    lr: float,
    damping: float,
    recenter: Callable | None,
    detach_weights: bool,
    tol: float,
    scale_cap: float | None = None,
    mad_points: int = 512,
) -> tuple[tuple, Tensor, Tensor]:
    """Batched robust LM on ``S`` problems. Returns ``(theta, converged (S,), scale (S,))``.

    ``resjac(theta, x) -> (r (S,N), J (S,N,P))``; ``retract(theta, delta (S,P)) -> theta``.
    Without a graph (no_grad or data that does not require grad) the loop stops early once every
    problem has converged; with a graph it always runs ``iterations`` steps.
    """
    S = x.shape[0]
    dt, dev = x.dtype, x.device
    early_exit = not (torch.is_grad_enabled() and x.requires_grad)
    srel = _sigma_rel(x, sigma_model)
    isrel = torch.reciprocal(srel)
    m = mask & active[:, None]
    mf = m.to(dt)
    iw0 = mf * isrel * isrel  # mask / sigma_rel^2
    all_active = bool(active.all())
    lam = torch.full((S,), damping, dtype=dt, device=dev)
    converged = torch.zeros(S, dtype=torch.bool, device=dev)
    sc = torch.ones(S, dtype=dt, device=dev)
    # constants as 0-dim tensors: an arithmetic op with a Python float costs about twice a tensor op here
    c_e12, c_e30, c_e6, c_e7 = _c(1e-12, x), _c(1e-30, x), _c(1e-6, x), _c(1e-7, x)
    c_up, c_down, c_lr = _c(10.0, x), _c(0.3, x), _c(-float(lr), x)
    m_mad = m[:, :mad_points]
    r, J = resjac(theta, x) if iterations else (None, None)
    eye = None
    for it in range(iterations):
        last = it == iterations - 1
        if scale is None:
            # MAD over the first mad_points entries (a random subsample, in raster order within the segment)
            rn = r[:, :mad_points] * isrel[:, :mad_points]
            sc = mad_scale(rn.detach() if detach_weights else rn, m_mad, floor=1e-6)
            if scale_cap is not None:  # a bad start inflates the MAD; the sensor bounds the noise
                sc = sc.clamp(max=scale_cap)
        else:
            sc = torch.full((S,), float(scale), dtype=dt, device=dev)
        isc = torch.reciprocal(sc).unsqueeze(1)
        isig = isrel * isc  # 1 / sigma
        u = r * isig
        w = robust_weight(u, loss, loss_k)
        if detach_weights:
            w = w.detach()
        w = w * iw0 * (isc * isc)
        Jw = J * w.unsqueeze(-1)
        JwT = Jw.transpose(1, 2)
        Hm = JwT @ J  # (S,P,P)
        g = (JwT @ r.unsqueeze(-1)).squeeze(-1)  # (S,P)
        P = Hm.shape[-1]
        if eye is None:
            eye = torch.eye(P, dtype=dt, device=dev)
        diag = Hm.diagonal(dim1=-2, dim2=-1)
        Hd = Hm + torch.diag_embed(torch.addcmul(diag.sum(-1, keepdim=True).mul(c_e12).add(c_e30), lam.unsqueeze(1), diag))
        if not all_active:
            Hd = torch.where(active[:, None, None], Hd, eye.expand_as(Hd))
            g = torch.where(active[:, None], g, torch.zeros_like(g))
        delta = torch.linalg.solve(Hd, g.unsqueeze(-1)).squeeze(-1).mul(c_lr)
        cand = retract(theta, delta)
        if recenter is not None:  # (a re-parametrisation of the same primitive: residuals unchanged)
            cand = recenter(cand, x, m)
        cost0 = torch.linalg.vecdot(robust_rho(u.detach(), loss, loss_k), mf)
        # residuals and Jacobian at the candidate, reused by the next iteration when it is accepted
        r1, J1 = resjac(cand, x, need_jac=not last)
        cost1 = torch.linalg.vecdot(robust_rho((r1 * isig).detach(), loss, loss_k), mf)
        # accept non-increasing steps; near convergence (|change| at rounding level) always accept, so the
        # unrolled map stays smooth (a flipping accept/reject decision would make its derivative jump)
        # (cost >= 0; a NaN or infinite candidate cost compares false)
        acc = cost1 <= torch.addcmul(cost0, cost0, c_e6).add(c_e30)
        if not all_active:
            acc = acc & active
        if bool(acc.all()):  # (the common case; keeps the candidate tensors, and their cached frames)
            theta, r, J = cand, r1, J1
        else:
            theta = tuple(torch.where(acc.view(-1, *([1] * (c.dim() - 1))), c, t) for c, t in zip(cand, theta))
            if not last:
                r = torch.where(acc[:, None], r1, r)
                J = torch.where(acc[:, None, None], J1, J)
        lam = torch.where(acc, (lam * c_down).clamp_min(1e-7), (lam * c_up).clamp_max(1e7))
        step = delta.detach().abs().amax(-1)
        tiny = (cost0 - cost1).abs() <= cost0.clamp_min(1e-30).mul(c_e7)
        converged = (step < tol) | tiny
        if early_exit and bool((converged | ~active).all()):
            break  # inference only (no graph): every problem has converged
    return theta, converged, sc


def _implicit_step(theta, resjac, retract, x, mask, active, *, loss, loss_k, scale, sigma_model, sc_hat):
    """One differentiable Newton step from a detached optimum ``theta`` (implicit-function gradient).

    With ``c(delta; x) = sum rho(r(theta (+) delta; x) / sigma)`` (robust cost in tangent
    coordinates), the step is ``delta* = -H^-1 g(x)`` with ``g = dc/d delta`` kept in the graph
    and the exact Hessian ``H = d^2 c / d delta^2`` (autograd, detached). At the optimum ``g = 0``
    so the values do not move, and ``d delta*/dx = -H^-1 dg/dx`` is the implicit-function
    theorem's derivative of the optimum. The robust scale is held fixed (its dependence on the
    data is ignored).
    """
    dt = x.dtype
    mf = (mask & active[:, None]).to(dt)
    theta = tuple(t.detach() for t in theta)
    S = x.shape[0]
    r0, J0 = resjac(theta, x.detach())
    P = J0.shape[-1]
    delta = torch.zeros(S, P, dtype=dt, device=x.device, requires_grad=True)

    def cost(xx, dl):
        th = retract(theta, dl)
        r, _ = resjac(th, xx, need_jac=False)
        sig = sc_hat.detach()[:, None] * _sigma_rel(xx, sigma_model)
        return (robust_rho(r / sig, loss, loss_k) * mf).sum()

    with torch.enable_grad():
        # exact Hessian on detached data (segments are independent: P backward passes give all blocks)
        (g0,) = torch.autograd.grad(cost(x.detach(), delta), delta, create_graph=True)
        rows = [torch.autograd.grad(g0[:, p].sum(), delta, retain_graph=p < P - 1)[0] for p in range(P)]
        Hm = torch.stack(rows, 1).detach()  # (S, P, P)
        # gradient w.r.t. delta at delta = 0, differentiable w.r.t. the data
        d0 = torch.zeros(S, P, dtype=dt, device=x.device, requires_grad=True)
        (g,) = torch.autograd.grad(cost(x, d0), d0, create_graph=x.requires_grad)
    eye = torch.eye(P, dtype=dt, device=x.device)
    Hm = 0.5 * (Hm + Hm.transpose(1, 2))
    diag = Hm.diagonal(dim1=-2, dim2=-1)
    Hd = Hm + (1e-12 * diag.abs().sum(-1, keepdim=True) + 1e-30)[..., None] * eye
    ok = active & torch.isfinite(Hd).all(-1).all(-1)
    Hd = torch.where(ok[:, None, None], Hd, eye.expand_as(Hd))
    g = torch.where(ok[:, None], g, torch.zeros_like(g))
    step = -torch.linalg.solve(Hd, g[..., None])[..., 0]
    return retract(theta, step)


def _normalize(v: Tensor) -> Tensor:
    return v * torch.rsqrt((v * v).sum(-1, keepdim=True).add(_c(1e-30, v)))


# ----------------------------------------------------------------------------- planes
def _plane_fns(c: Tensor, cos_min: float | None = None):
    """Plane residual/Jacobian in centred coordinates (``r = n . (x - c) + e``).

    With ``cos_min``: the residual along the viewing ray in depth units,
    ``r_orth * ray_z / (n . ray)`` (exact for planes; ``|n . ray|`` clamped at ``cos_min``), the
    maximum-likelihood residual under depth noise. Exact Jacobian.
    """

    cache: dict = {}

    def rays(x):
        # unit viewing rays, computed once per point tensor (they do not depend on the parameters)
        if cache.get("x") is not x:
            cache["x"], cache["d"] = x, x / torch.sqrt((x * x).sum(-1, keepdim=True) + 1e-20)
        return cache["d"]

    def resjac(theta, x, need_jac=True):
        n, e = theta
        p = x - c[:, None]
        r = (p @ n[:, :, None])[..., 0] + e[:, None]
        if cos_min is not None:
            d = rays(x)
            nd = (d @ n[:, :, None])[..., 0]
            nd = torch.copysign(nd.abs().clamp_min(cos_min), nd)
            fac = -d[..., 2] / nd  # > 0 for normals facing the camera
            r_out = r * fac
        else:
            r_out = r
        if not need_jac:
            return r_out, None
        Bn = tangent_basis(n)
        pb = p @ Bn
        if cos_min is None:
            return r_out, torch.cat([pb, torch.ones_like(r)[..., None]], -1)
        db = d @ Bn
        J = torch.cat([(pb - (r / nd)[..., None] * db) * fac[..., None], fac[..., None]], -1)
        return r_out, J

    def retract(theta, delta):
        n, e = theta
        Bn = tangent_basis(n)
        return _normalize(n + (Bn @ delta[:, :2, None])[..., 0]), e + delta[:, 2]

    return resjac, retract


# ----------------------------------------------------------------------------- planes: inverse-depth fast path
def _plane_ray_fns(cos_min: float):
    """Plane ray residual in inverse-depth parameters ``m = -n / d`` (3 dof, no manifold).

    A pixel's ray ``q = x / z`` (``q_z = 1``) meets the plane ``n . x + d = 0`` at depth
    ``1 / (m . q)``, so the ray residual (model depth minus observed depth) is
    ``r = (1 - z s) / s_c`` with ``s = m . q`` and ``s_c = max(s, cos_min |q| |m|)`` (the
    incidence cosine clamp of the viewing ray; ``s > 0`` for every point in front of a plane that
    fits it). Exactly the
    residual of :func:`_plane_fns`; ``m`` is sign-free (``(n, d)`` and ``(-n, -d)`` give one ``m``).
    Jacobian ``dr/dm = -q / s^2`` (clamped rays: ``-z q / s_c``).
    """

    def resjac(theta, x, need_jac=True):
        (m,) = theta
        pos = x[..., 2] > 1e-6  # padding (zeros): a dummy ray at depth 1
        z = torch.where(pos, x[..., 2], torch.ones_like(x[..., 2]))
        q = torch.where(pos[..., None], x / z[..., None], torch.tensor([0.0, 0.0, 1.0], dtype=x.dtype, device=x.device))
        s = (q @ m[:, :, None])[..., 0]
        lim = cos_min * torch.sqrt((q * q).sum(-1) * (m * m).sum(-1, keepdim=True) + 1e-30)
        clamped = s < lim
        s_c = torch.where(clamped, lim, s)
        r = (1 - z * s) / s_c
        if not need_jac:
            return r, None
        f = torch.where(clamped, z / s_c, 1 / (s_c * s_c))
        return r, -q * f[..., None]

    def retract(theta, delta):
        return (theta[0] + delta,)

    return resjac, retract


def _plane_ray_irls(
    m: Tensor,
    x: Tensor,
    mask: Tensor,
    active: Tensor,
    *,
    iterations: int,
    loss: str,
    loss_k: float | None,
    scale: float | None,
    sigma_model: str,
    lr: float,
    damping: float,
    tol: float,
    cos_min: float,
    scale_cap: float | None,
    mad_stride: int | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Robust Gauss-Newton (IRLS) on the inverse-depth plane parameters ``m (S, 3)``.

    Per iteration: one pass over the points for the residuals ``r = 1/s - z`` (``s = m . q``),
    the robust weights ``w`` and the weighted moments of the rays' features
    ``(qx^2, qx qy, qy^2, qx, qy, 1)`` under ``w f^2`` and ``w f r`` (``f = 1/s^2``), all in one
    ``(S, 6, N) @ (S, N, 2)`` product. They give the ``3 x 3`` Gauss-Newton matrix
    ``sum w f^2 q q^T`` and the gradient ``-sum w f r q`` (``q = (qx, qy, 1)``). Inverse depth is
    linear in ``m`` (``1/z = m . q``), so the problem is nearly linear and needs no accept/reject
    test (a damped GN step, Marquardt ``damping`` relative to ``diag(H)``). The MAD scale is taken
    over every ``mad_stride``-th point (spread over the segment; default: about 128 points). Returns
    ``(m, converged (S,), scale (S,))``; without a graph it stops once all have converged.
    """
    S, dt, dev = x.shape[0], x.dtype, x.device
    graph = torch.is_grad_enabled() and (x.requires_grad or m.requires_grad)
    early_exit = not graph
    mf = (mask & active[:, None]).to(dt)
    z = torch.where(mask, x[..., 2], torch.ones_like(x[..., 2]))  # padding: a dummy ray at depth 1
    iz = torch.reciprocal(z)
    qx = x[..., 0] * iz  # (padding: x = 0 -> q = (0, 0, 1))
    qy = x[..., 1] * iz
    one = torch.ones_like(z)
    # (S, 6, N): rows contiguous, so the moments contract along N (~2x faster than (S, N, 6))
    lim0 = cos_min * torch.sqrt(qx * qx + qy * qy + 1)  # cos_min |q|
    srel = _sigma_rel(x, sigma_model)
    isrel = torch.reciprocal(srel)
    iw = mf * isrel * isrel  # (S, N) mask / sigma_rel^2
    # the constant per-point weight mask / sigma_rel^2 is folded into the features
    feat = torch.stack([qx * qx, qx * qy, qy * qy, qx, qy, one], 1) * iw.unsqueeze(1)
    if mad_stride is None:  # about 128 points per segment for the MAD
        mad_stride = max(1, x.shape[1] // 128)
    m_mad = mask[:, ::mad_stride].contiguous()
    converged = torch.zeros(S, dtype=torch.bool, device=dev)
    sc = torch.full((S,), 1.0 if scale is None else float(scale), dtype=dt, device=dev)
    eye = torch.eye(3, dtype=dt, device=dev)
    k = (HUBER_K if loss_k is None else loss_k) if loss == "huber" else None
    # feature index of H[i, j] (q = (qx, qy, 1)): [[0,1,3],[1,2,4],[3,4,5]]
    hidx = torch.tensor([[0, 1, 3], [1, 2, 4], [3, 4, 5]], device=dev)
    buf = None if graph else torch.empty(S, 2, x.shape[1], dtype=dt, device=dev)
    all_active = bool(active.all())
    c_e12, c_e30, c_lr = _c(1e-12, x), _c(1e-30, x), _c(-float(lr), x)
    c_damp, c_k = _c(float(damping), x), (_c(float(k), x) if k is not None else None)
    c_tol = _c(float(tol), x)
    for _ in range(iterations):
        s = torch.addcmul(torch.addcmul(m[:, 2:3], qx, m[:, 0:1]), qy, m[:, 1:2])  # m . q = 1 / (model depth)
        # incidence clamp s >= cos_min |q| |m| (s > 0 for every point in front of a plane that fits them;
        # a negative s, an outlier behind the camera's view of the plane, is clamped as well)
        s_c = torch.maximum(s, lim0 * torch.linalg.vector_norm(m, dim=-1, keepdim=True))
        inv = torch.reciprocal(s_c)
        r = torch.addcmul(inv, z, s * inv, value=-1.0)  # (1 - z s) / s_c  (= 1/s - z unclamped)
        rn = r * isrel
        if scale is None:
            sc = mad_scale(rn[:, ::mad_stride].contiguous(), m_mad, floor=1e-6)
            if scale_cap is not None:
                sc = sc.clamp(max=scale_cap)
        isc = torch.reciprocal(sc).unsqueeze(1)
        f = inv * inv  # dr/dm = -f q (exact where the ray is not clamped; grazing rays are rare)
        if k is not None and buf is not None:  # Huber without a graph: in place (k sc / 0 = inf -> 1)
            wf = torch.div(sc.mul(c_k).unsqueeze(1), rn.abs_()).clamp_(max=1.0).mul_(f)
        else:
            if k is not None:  # Huber: min(1, k sc / |rn|); the per-segment 1/sc^2 is applied to the moments
                w = torch.div(sc.mul(c_k).unsqueeze(1), rn.abs().clamp_min(1e-30)).clamp(max=1.0)
            else:
                w = robust_weight(rn * isc, loss, loss_k)
            wf = w * f
        if buf is None:
            A = torch.stack([wf * f, wf * r], 1)
        else:  # no graph: write both rows in place
            torch.mul(wf, f, out=buf[:, 0])
            torch.mul(wf, r, out=buf[:, 1])
            A = buf
        mom = (feat @ A.transpose(1, 2)) * (isc * isc).unsqueeze(-1)  # (S, 6, 2)
        Hm = mom[:, :, 0][:, hidx]  # (S, 3, 3)
        g = -mom[:, 3:, 1]  # (S, 3)
        diag = Hm.diagonal(dim1=-2, dim2=-1)
        Hd = Hm + torch.diag_embed(torch.addcmul(diag.sum(-1, keepdim=True).mul(c_e12).add(c_e30), c_damp, diag))
        if not all_active:
            Hd = torch.where(active[:, None, None], Hd, eye.expand_as(Hd))
            g = torch.where(active[:, None], g, torch.zeros_like(g))
        # (inactive problems solve eye @ delta = 0; non-finite step components are dropped)
        delta = torch.nan_to_num(torch.linalg.solve(Hd, g.unsqueeze(-1)).squeeze(-1).mul(c_lr), nan=0.0, posinf=0.0, neginf=0.0)
        m = m + delta
        converged = torch.linalg.vector_norm(delta, dim=-1) < torch.linalg.vector_norm(m, dim=-1).mul(c_tol)
        if not all_active:
            converged = converged | ~active
        if early_exit and bool(converged.all()):
            break
    return m, converged, sc


def refine_planes(
    points: Tensor,
    mask: Tensor,
    normal: Tensor,
    d: Tensor,
    active: Tensor | None = None,
    *,
    iterations: int = 10,
    mode: str = "unrolled",
    loss: str = "huber",
    loss_k: float | None = None,
    scale: float | None = None,
    sigma_model: str = "kinect",
    lr: float = 1.0,
    damping: float = 1e-3,
    tol: float = 1e-7,
    scale_cap: float | None = None,
    cos_min: float | None = 0.1,
) -> tuple[Tensor, Tensor, dict]:
    """Robust LM refinement of ``S`` planes.

    Args:
        points: ``(S, N, 3)`` metres; mask ``(S, N)`` bool.
        normal: ``(S, 3)`` unit initial normals; d: ``(S,)`` metres (``n . x + d = 0``).
        active: ``(S,)`` bool, problems to solve (others are returned unchanged).
        cos_min: residuals along the viewing rays in depth units (``None``: orthogonal).
        (other keywords: see :func:`refine_primitives`)

    Returns:
        ``normal (S, 3)`` (towards the camera), ``d (S,)``, info dict with ``converged (S,)``,
        ``rms (S,)`` metres (plain RMS of the residuals over the fitted points), ``scale (S,)``.
    """
    S = points.shape[0]
    active = torch.ones(S, dtype=torch.bool, device=points.device) if active is None else active
    n0 = _normalize(normal)
    kw = dict(loss=loss, loss_k=loss_k, scale=scale, sigma_model=sigma_model)
    if cos_min is not None:
        return _refine_planes_ray(points, mask, n0, d, active, mode=mode, iterations=iterations, lr=lr,
                                  damping=damping, tol=tol, scale_cap=scale_cap, cos_min=cos_min, **kw)
    c = weighted_mean(points, mask=mask)
    e0 = (n0 * c).sum(-1) + d
    resjac, retract = _plane_fns(c, cos_min)
    if mode == "implicit":
        with torch.no_grad():
            th, conv, sc = _robust_lm((n0.detach(), e0.detach()), resjac, retract, points.detach(), mask, active,
                                      iterations=iterations, lr=lr, damping=damping, recenter=None,
                                      detach_weights=True, tol=tol, scale_cap=scale_cap, **kw)
        if torch.is_grad_enabled() and points.requires_grad:  # no graph wanted: the optimum is the answer
            th = _implicit_step(th, resjac, retract, points, mask, active, sc_hat=sc, **kw)
    else:
        th, conv, sc = _robust_lm((n0, e0), resjac, retract, points, mask, active, iterations=iterations, lr=lr,
                                  damping=damping, recenter=None, detach_weights=False, tol=tol, scale_cap=scale_cap, **kw)
    n, e = th
    # orientation towards the camera (the fit may flip the sign freely)
    flip = ((n * c).sum(-1) - 0 > 0)
    s = torch.where(flip, -1.0, 1.0).to(n.dtype)
    n = n * s[:, None]
    e = e * s
    dd = e - (n * c).sum(-1)
    r = plane_residuals(points, n, dd)
    rms = torch.sqrt(masked_mean(r.detach() ** 2, mask))
    return n, dd, {"converged": conv, "rms": rms, "scale": sc}


def _refine_planes_ray(points, mask, n0, d, active, *, mode, iterations, lr, damping, tol, scale_cap, cos_min,
                       loss, loss_k, scale, sigma_model):
    """:func:`refine_planes` with ray residuals: IRLS on ``m = -n / d`` (see :func:`_plane_ray_irls`)."""
    dt = points.dtype
    # planes through the camera centre (d ~ 0) are seen edge-on: no inverse-depth form, not refined
    d_ok = d.detach().abs() > 1e-6
    active = active & d_ok
    m0 = -n0 / torch.where(d_ok, d, torch.ones_like(d))[:, None]
    kw = dict(loss=loss, loss_k=loss_k, scale=scale, sigma_model=sigma_model)
    lm = dict(iterations=iterations, lr=lr, damping=damping, tol=tol, cos_min=cos_min, scale_cap=scale_cap, **kw)
    if mode == "implicit":
        with torch.no_grad():
            m, conv, sc = _plane_ray_irls(m0.detach(), points.detach(), mask, active, **lm)
        if torch.is_grad_enabled() and points.requires_grad:
            resjac, retract = _plane_ray_fns(cos_min)
            (m,) = _implicit_step((m,), resjac, retract, points, mask, active, sc_hat=sc, **kw)
    else:
        m, conv, sc = _plane_ray_irls(m0, points, mask, active, **lm)
    mn = torch.sqrt((m * m).sum(-1) + 1e-30)
    n = -m / mn[:, None]  # d = 1 / |m| > 0: the normal faces the camera
    dd = 1.0 / mn
    n = torch.where(active[:, None], n, n0)
    dd = torch.where(active, dd, d)
    with torch.no_grad():
        r = (points.detach() * n.detach().unsqueeze(1)).sum(-1) + dd.detach().unsqueeze(1)
        rms = torch.sqrt(masked_mean(r * r, mask))
    del dt
    return n, dd, {"converged": conv, "rms": rms, "scale": sc}


# ----------------------------------------------------------------------------- cylinders
def _cyl_fns(cos_min: float | None, a_ref: Tensor):
    """Cylinder residual/Jacobian, retraction and re-centring (closures sharing caches).

    ``cos_min=None``: orthogonal distances ``||(I - a a^T)(x - o)|| - r``.
    Otherwise residuals along the viewing rays, in depth units: ``z_obs - z_model`` where
    ``z_model`` is the depth of the ray through the point at its (near) intersection with the
    cylinder. Depth noise runs along the rays; the orthogonal fit of a partially seen cylinder under
    such noise underestimates the radius (about -1 to -2 mm at 4-7 cm radius and 1.5x Kinect noise
    at 1.5 m), the ray fit does not. Rays that miss the current cylinder fall back to
    ``r_orth / cos_min``; the Jacobian's incidence factor is clamped at ``cos_min``.
    Jacobian by implicit differentiation of ``|(y - o)_perp|^2 = r^2`` at ``y = s * ray``.

    The tangent basis ``(b1, b2)`` of an axis ``a`` is ``b1 = a x e / |a x e|``, ``b2 = a x b1``
    with a helper axis ``e`` fixed per problem (the coordinate axis least aligned with the
    initial axis ``a_ref``; refined axes turning more than ``max_turn`` are rejected, so ``a``
    never comes near ``e``). Frames are remembered for the last two axis tensors (the LM evaluates
    a candidate and retracts from it in the next step).
    """
    e = torch.zeros_like(a_ref).scatter_(-1, a_ref.detach().abs().argmin(-1, keepdim=True), 1.0)
    frames: list = []
    cache: dict = {}

    def frame(a):
        # (S, 3, 3) with columns a, b1, b2
        for t, F in frames:
            if t is a:
                return F
        b1 = torch.linalg.cross(a, e)
        b1 = b1 * torch.rsqrt((b1 * b1).sum(-1, keepdim=True).add(_c(1e-30, b1)))
        F = torch.stack([a, b1, torch.linalg.cross(a, b1)], -1)
        frames.append((a, F))
        if len(frames) > 2:
            frames.pop(0)
        return F

    def rays(x):
        # [x; d] stacked for one matmul per evaluation, |x| and the rays' z (independent of the parameters)
        if cache.get("x") is not x:
            xn = torch.sqrt((x * x).sum(-1) + 1e-20)
            d = x / xn[..., None]
            cache["x"], cache["xn"], cache["dz"], cache["xd"] = x, xn, d[..., 2], torch.cat([x, d], 1)
        return cache["xn"], cache["dz"], cache["xd"]

    def resjac(theta, x, need_jac=True):
        # everything in the frame (a, b1, b2): the cross-section is a circle of radius R around
        # oB = (o . b1, o . b2); a point's offset from the axis is x_B - oB
        a, o, R = theta
        F = frame(a)
        N = x.shape[1]
        oF = o.unsqueeze(1) @ F  # (S, 1, 3): o . a, o . b1, o . b2
        oa, oB = oF[..., 0], oF[..., 1:]
        if cos_min is None:
            xF = x @ F
            hit_all = True
        else:
            xn, dz, xd = rays(x)
            XF = xd @ F  # (S, 2N, 3): the points and their unit rays in the frame
            xF, dF = XF[:, :N], XF[:, N:]
            da, dB = dF[..., 0], dF[..., 1:]
            # ray s * d meets the circle: A s^2 - 2 beta s + C = 0 in the cross-section
            A = torch.addcmul(_c(1.0, da), da, da, value=-1.0).clamp_min(1e-20)  # |d_B|^2 (d is a unit vector)
            beta = (dB * oB).sum(-1)
            C = (oB * oB).sum(-1) - (R * R).unsqueeze(1)
            disc = torch.addcmul(beta * beta, A, C, value=-1.0)
            hit = disc > 0
            hit_all = bool(hit.all())
            s_ = (beta - torch.sqrt(disc if hit_all else torch.where(hit, disc, torch.ones_like(disc)))) / A
            r = (xn - s_) * dz
        if cos_min is None or not hit_all:  # orthogonal residuals (the fallback of rays that miss)
            pB = xF[..., 1:] - oB  # (S, N, 2) offset from the axis
            rho = torch.sqrt((pB * pB).sum(-1).add(_c(1e-20, pB)))
            r_orth = rho - R.unsqueeze(1)
            r = r_orth if cos_min is None else torch.where(hit, r, r_orth / cos_min)
        if not need_jac:
            return r, None
        if cos_min is None or not hit_all:
            t = xF[..., 0] - oa
            qb = pB / rho.unsqueeze(-1)
            J = torch.cat([-t.unsqueeze(-1) * qb, -qb, -torch.ones_like(rho).unsqueeze(-1)], -1)  # orthogonal
        if cos_min is not None:
            # ray: y = s d on the surface; implicit differentiation of |(y - o)_perp|^2 = R^2 at fixed pixel
            ty = s_ * da - oa
            qyb = s_.unsqueeze(-1) * dB - oB
            den = (qyb * dB).sum(-1)  # < 0 on the near side; |den| = R cos(incidence)
            lim = R.unsqueeze(1).mul(_c(float(cos_min), R)).clamp_min(1e-12)
            den = torch.where(den.abs() < lim, -lim, den)
            fac = dz / den
            qf = qyb * fac.unsqueeze(-1)
            J_ray = torch.cat([ty.unsqueeze(-1) * qf, qf, (R.unsqueeze(1) * fac).unsqueeze(-1)], -1).neg()
            J = J_ray if hit_all else torch.where(hit.unsqueeze(-1), J_ray, J / cos_min)
        return r, J

    def retract(theta, delta):
        a, o, R = theta
        Ba = frame(a)[..., 1:]  # (S, 3, 2)
        U = Ba @ delta[:, :4].reshape(-1, 2, 2).transpose(1, 2)  # columns: axis step, origin step
        return _normalize(a + U[..., 0]), o + U[..., 1], R + delta[:, 4]

    def recenter(theta, x, m):
        """Slide the origin along the axis to the points' mean (same cylinder, better conditioning)."""
        a, o, R = theta
        if cache.get("xm") is not x:
            cache["xm"], cache["xbar"] = x, weighted_mean(x, mask=m)
        tm = ((cache["xbar"] - o) * a).sum(-1, keepdim=True)
        return a, o + tm * a, R

    return resjac, retract, recenter


def refine_cylinders(
    points: Tensor,
    mask: Tensor,
    axis: Tensor,
    origin: Tensor,
    radius: Tensor,
    active: Tensor | None = None,
    *,
    iterations: int = 10,
    mode: str = "unrolled",
    loss: str = "huber",
    loss_k: float | None = None,
    scale: float | None = None,
    sigma_model: str = "kinect",
    lr: float = 1.0,
    damping: float = 1e-3,
    tol: float = 1e-7,
    scale_cap: float | None = None,
    cos_min: float | None = 0.1,
) -> tuple[Tensor, Tensor, Tensor, dict]:
    """Robust LM refinement of ``S`` cylinders (axis, origin and radius jointly).

    Args:
        points: ``(S, N, 3)`` metres; mask ``(S, N)`` bool.
        axis: ``(S, 3)`` initial unit axes; origin ``(S, 3)`` points on the axes; radius ``(S,)``.
        active: ``(S,)`` bool.
        cos_min: residuals along the viewing rays (depth units), the incidence cosine of the
            Jacobian clamped at this (``None``: orthogonal point-to-surface distances).

    Returns:
        ``axis (S, 3)``, ``origin (S, 3)`` (the point of the refined axis nearest the input
        origin), ``radius (S,)``, info dict (``converged``, ``rms``, ``scale``).
    """
    S = points.shape[0]
    active = torch.ones(S, dtype=torch.bool, device=points.device) if active is None else active
    a0 = _normalize(axis)
    _cyl_resjac, _cyl_retract, _cyl_recenter = _cyl_fns(cos_min, a0)
    x_fit = points if mode != "implicit" else points.detach()
    th0 = _cyl_recenter((a0, origin, radius), x_fit, mask)
    kw = dict(loss=loss, loss_k=loss_k, scale=scale, sigma_model=sigma_model)
    if mode == "implicit":
        with torch.no_grad():
            th, conv, sc = _robust_lm(tuple(t.detach() for t in th0), _cyl_resjac, _cyl_retract, x_fit, mask,
                                      active, iterations=iterations, lr=lr, damping=damping, recenter=_cyl_recenter,
                                      detach_weights=True, tol=tol, scale_cap=scale_cap, **kw)
        if torch.is_grad_enabled() and points.requires_grad:
            th = _implicit_step(th, _cyl_resjac, _cyl_retract, points, mask, active, sc_hat=sc, **kw)
    else:
        th, conv, sc = _robust_lm(th0, _cyl_resjac, _cyl_retract, points, mask, active, iterations=iterations, lr=lr,
                                  damping=damping, recenter=_cyl_recenter, detach_weights=False, tol=tol, scale_cap=scale_cap, **kw)
    a, o, R = th
    # keep the caller's origin convention: the point of the new axis closest to the input origin
    o = o + ((origin - o) * a).sum(-1, keepdim=True) * a
    r = cylinder_residuals(points, a, o, R)
    rms = torch.sqrt(masked_mean(r.detach() ** 2, mask))
    return a, o, R, {"converged": conv, "rms": rms, "scale": sc}


# ----------------------------------------------------------------------------- public entry
def _as_param(v, dtype, device, shape: tuple) -> Tensor:
    t = v if isinstance(v, Tensor) else torch.as_tensor(v)
    t = t.to(device=device, dtype=dtype)
    return t.reshape(shape)


def _seg_cls(s: Segment) -> SurfaceClass | None:
    try:
        return SurfaceClass.parse(s.cls)
    except (ValueError, KeyError, TypeError):
        return None


def refine_primitives(
    frames: Frames,
    segmentation: Sequence[SegmentationResult],
    iterations: int = 10,
    mode: str = "unrolled",
    loss: str = "huber",
    scale: float | None = None,
    lr: float = 1.0,
    min_points: int = 30,
    max_points: int = 1024,
    sigma_model: str = "kinect",
    loss_k: float | None = None,
    damping: float = 1e-3,
    tol: float = 1e-7,
    reinit: bool = False,
    reinit_ratio: float = 0.5,
    collinear_th: float = 1e-4,
    min_arc: float = 0.35,
    max_radius: float = 5.0,
    max_turn: float = 0.5,
    planar_th: float = 0.1,
    cos_min: float | None = 0.1,
    sensor_sigma: float = KINECT_SIGMA,
    max_scale_factor: float = 3.0,
    seed: int = 0,
) -> list[SegmentationResult]:
    """Refine the plane and cylinder parameters of segmentation results by robust geometric fitting.

    Args:
        frames: :class:`Frames` batch (``B`` frames); the points are ``unproject(frames)``, so the
            result is differentiable w.r.t. ``frames.depth`` and ``frames.K``.
        segmentation: ``B`` :class:`SegmentationResult` (e.g. from :func:`env3d_torch.segment`);
            label images ``(H, W)``; segments of class PLANE (``params`` ``normal``, ``d``) and
            CYLINDER (``axis``, ``origin``, ``radius``, ``height``) are refined, others copied.
        iterations: number of LM steps (fixed; unrolled in the graph in ``"unrolled"`` mode).
        mode: ``"unrolled"`` (differentiate through all steps) or ``"implicit"`` (solve without
            graph, then one differentiable GN step: implicit-function gradient at the optimum).
        loss: robust loss, ``"huber"`` (k = 1.345), ``"cauchy"`` (c = 2.3849) or ``"l2"``.
        scale: robust residual scale. With ``sigma_model="kinect"``: sigma at 1 m depth in metres
            (sensor: 1.425e-3); with ``"constant"``: sigma in metres. ``None`` (default): MAD
            estimate of the normalised residuals per segment and iteration.
        lr: step length factor of the LM step (1 = full step).
        min_points: fewer valid points than this -> degenerate.
        max_points: at most this many points per segment are fitted (seeded subsample).
        sigma_model: per-point noise model, ``"kinect"`` (``sigma ~ z^2``) or ``"constant"``.
        loss_k: threshold of the robust loss in units of the scale (default per loss).
        damping: initial LM damping (Marquardt, relative to diag(H)).
        tol: step size (rad / m) below which a segment counts as converged.
        reinit: also start from a closed-form fit of the gathered points (plane PCA; Kasa circle
            along the input axis, with Cauchy weights from the input's residuals) and start from it
            when its median residual is below ``reinit_ratio`` times the input's.
        reinit_ratio: see ``reinit``.
        collinear_th: ratio of the two largest eigenvalues of the point scatter below which the
            points count as collinear (degenerate).
        min_arc: cylinders whose points span less than this arc (radians) around the axis are
            degenerate (radius not observable).
        max_radius: refined radii above this (metres) are rejected as degenerate.
        max_turn: a refined normal / axis turning more than this (radians) from the input is
            rejected (the fit ran off, e.g. on a segment made of two surfaces).
        planar_th: planes whose point scatter has ``lambda_min / lambda_mid`` above this (a thin
            sliver seen edge-on, or not planar) do not determine a normal: degenerate.
        cos_min: residuals are depth differences along the viewing rays (depth noise runs along
            them; orthogonal distances bias a partially seen cylinder's radius low); ``cos_min``
            clamps the incidence cosine (planes: of the residual; cylinders: of the Jacobian, and
            it scales the fallback for rays that miss the cylinder). ``None`` = orthogonal
            distances.
        sensor_sigma: noise coefficient of the sensor (m at 1 m depth; Kinect 1.425e-3).
        max_scale_factor: with ``sigma_model="kinect"`` and ``scale=None``, the MAD scale is
            capped at ``max_scale_factor * sensor_sigma`` (a poor start inflates the MAD and lets
            outliers win; the sensor bounds the true noise).
        seed: seed of the deterministic subsample.

    Returns:
        ``B`` new :class:`SegmentationResult` with the same labels and segments, refined
        ``params`` (tensors; cylinder ``height`` recomputed over all segment pixels) and
        ``extra["converged"]``, ``extra["degenerate"]``, ``extra["rms"]`` (metres),
        ``extra["n_fit"]`` (points used). ``meta["refine_ms"]`` holds the wall time.

    Raises:
        TypeError: ``frames`` not :class:`Frames`, ``segmentation`` not a sequence of results.
        ValueError: length mismatch, label image of wrong size, bad ``mode``/``loss``/numbers.
    """
    t0 = time.perf_counter()
    if not isinstance(frames, Frames):
        raise TypeError(f"frames must be env3d_torch.Frames, got {type(frames).__name__}")
    if isinstance(segmentation, SegmentationResult):
        segmentation = [segmentation]
    if not isinstance(segmentation, (list, tuple)) or not all(isinstance(s, SegmentationResult) for s in segmentation):
        raise TypeError("segmentation must be a list of SegmentationResult (one per frame)")
    B, H, W = frames.B, frames.H, frames.W
    if len(segmentation) != B:
        raise ValueError(f"segmentation has {len(segmentation)} results but frames has batch size {B}")
    iterations = check_int(iterations, "iterations", 0)
    min_points = check_int(min_points, "min_points", 3)
    max_points = check_int(max_points, "max_points", 3)
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
    if loss not in _LOSSES:
        raise ValueError(f"loss must be one of {_LOSSES}, got {loss!r}")
    if sigma_model not in _SIGMA_MODELS:
        raise ValueError(f"sigma_model must be one of {_SIGMA_MODELS}, got {sigma_model!r}")
    if scale is not None:
        scale = check_positive(scale, "scale")
    check_positive(lr, "lr")
    check_positive(damping, "damping", allow_zero=True)
    check_positive(min_arc, "min_arc", allow_zero=True)
    check_positive(max_radius, "max_radius")
    check_positive(max_turn, "max_turn")
    check_positive(planar_th, "planar_th")
    if cos_min is not None:
        cos_min = check_positive(cos_min, "cos_min")
    if loss_k is not None:
        check_positive(loss_k, "loss_k")
    check_positive(sensor_sigma, "sensor_sigma")
    check_positive(max_scale_factor, "max_scale_factor")
    scale_cap = sensor_sigma * max_scale_factor if sigma_model == "kinect" else None

    dev, dt = frames.device, frames.dtype
    labels = []
    for b, res in enumerate(segmentation):
        lab = res.labels if isinstance(res.labels, Tensor) else torch.as_tensor(res.labels)
        if lab.dim() == 3 and lab.shape[0] == 1:
            lab = lab[0]
        if tuple(lab.shape) != (H, W):
            raise ValueError(f"segmentation[{b}].labels must have shape ({H}, {W}), got {tuple(lab.shape)}")
        labels.append(lab.to(dev).long())
    labels_t = (labels[0].unsqueeze(0) if B == 1 else torch.stack(labels)) if B else torch.zeros(0, H, W, dtype=torch.long, device=dev)

    # ---- collect the segments to refine
    planes, cyls = [], []  # (b, index in res.segments)
    for b, res in enumerate(segmentation):
        for i, s in enumerate(res.segments):
            c = _seg_cls(s)
            p = s.params or {}
            if c == SurfaceClass.PLANE and "normal" in p and "d" in p:
                planes.append((b, i))
            elif c == SurfaceClass.CYLINDER and all(k in p for k in ("axis", "origin", "radius")):
                cyls.append((b, i))
    allsegs = planes + cyls
    S, SP = len(allsegs), len(planes)
    out_extra: dict[tuple[int, int], tuple[dict, dict]] = {}

    if S:
        seg_frame = torch.tensor([b for b, _ in allsegs], dtype=torch.long, device=dev)
        seg_label = torch.tensor([int(segmentation[b].segments[i].id) for b, i in allsegs], dtype=torch.long, device=dev)
        # only the selected pixels are unprojected (depth * ray, exactly as unproject(frames)): no full-frame pass
        pix_k, slot, N, count, _, (pix_all, seg_all) = _select_pixels(
            labels_t, seg_frame, seg_label, max_points, seed, frames.valid, all_from=SP, need_sidx=False)
        rays_t = _rays_rows(pixel_rays(frames.K.to(dt), H, W))  # (B*H*W, 3)
        depth_flat = frames.depth.reshape(-1)

        def fetch(pix):
            return rays_t.index_select(0, pix) * depth_flat.index_select(0, pix)[:, None]

        # gather straight into the padded (S*N) layout: source pixel of every slot (padding: pixel 0, zeroed)
        src = torch.zeros(S * N, dtype=torch.long, device=dev).index_copy_(0, slot, pix_k)
        mask = torch.zeros(S * N, dtype=torch.bool, device=dev).index_fill_(0, slot, True)
        dsel = depth_flat.index_select(0, src) * mask.to(dt)
        pts = (rays_t.index_select(0, src) * dsel[:, None]).view(S, N, 3)
        mask = mask.view(S, N)
        nfit = mask.sum(1)
        # degeneracy of the point sets (collinear / too few): scatter about each segment's first point
        with torch.no_grad():
            xd = pts.detach()
            xr = (xd - xd[:, :1]) * mask[..., None].to(dt)
            nf = nfit.clamp_min(1).to(dt)
            cr = xr.sum(1) / nf[:, None]
            C = (xr.transpose(1, 2) @ xr) / nf[:, None, None] - cr[:, :, None] * cr[:, None, :]
            ev = torch.linalg.eigvalsh(C)  # ascending
            collinear = ev[:, 1] < collinear_th * ev[:, 2].clamp_min(1e-30)
            few = nfit < min_points
        ok_pts = ~(collinear | few)

        results_p = results_c = None
        if SP:
            segp = [segmentation[b].segments[i] for b, i in planes]
            n_in = torch.stack([_as_param(s.params["normal"], dt, dev, (3,)) for s in segp])
            d_in = torch.stack([_as_param(s.params["d"], dt, dev, ()) for s in segp])
            P_pts, P_mask = pts[:SP], mask[:SP]
            finite_in = torch.isfinite(n_in).all(-1) & torch.isfinite(d_in) & (n_in.norm(dim=-1) > 1e-9)
            act = ok_pts[:SP] & finite_in
            n0 = torch.where(finite_in[:, None], n_in, torch.tensor([0.0, 0.0, -1.0], dtype=dt, device=dev))
            n0 = _normalize(n0)
            d0 = torch.where(finite_in, d_in, torch.zeros_like(d_in))
            if reinit:
                # (weights kept in the graph: the restart is a smooth function of the data)
                r_in = plane_residuals(P_pts, n0, d0)
                w_in = _reinit_weights(r_in, _masked_abs_median(r_in, P_mask), finite_in)
                med_in = _masked_abs_median(r_in.detach(), P_mask)
                nf, df, _ = fit_plane(P_pts, weights=w_in, mask=P_mask)
                with torch.no_grad():
                    med_f = _masked_abs_median(plane_residuals(P_pts.detach(), nf.detach(), df.detach()), P_mask)
                    use_f = (med_f < reinit_ratio * med_in) | ~finite_in
                n0 = torch.where(use_f[:, None], nf, n0)
                d0 = torch.where(use_f, df, d0)
            n_r, d_r, info = refine_planes(P_pts, P_mask, n0, d0, act, iterations=iterations, mode=mode, loss=loss,
                                           loss_k=loss_k, scale=scale, sigma_model=sigma_model, lr=lr, damping=damping, tol=tol,
                                           scale_cap=scale_cap, cos_min=cos_min)
            with torch.no_grad():
                # thick point sets (lambda_min / lambda_mid large: a sliver seen edge-on, or not a plane)
                # do not determine a normal; a refined normal turning far from the input means the fit
                # ran off (e.g. a segment made of two surfaces): keep the input in both cases
                thick = ev[:SP, 0] > planar_th * ev[:SP, 1].clamp_min(1e-30)
                turn = torch.acos((n_r.detach() * n0.detach()).sum(-1).abs().clamp(max=1.0))
            good = act & ~thick & (turn <= max_turn) & torch.isfinite(n_r).all(-1) & torch.isfinite(d_r)
            results_p = (n_r, d_r, info, good, act)
        if S - SP:
            segc = [segmentation[b].segments[i] for b, i in cyls]
            a_in = torch.stack([_as_param(s.params["axis"], dt, dev, (3,)) for s in segc])
            o_in = torch.stack([_as_param(s.params["origin"], dt, dev, (3,)) for s in segc])
            r_in = torch.stack([_as_param(s.params["radius"], dt, dev, ()) for s in segc])
            C_pts, C_mask = pts[SP:], mask[SP:]
            finite_in = (torch.isfinite(a_in).all(-1) & torch.isfinite(o_in).all(-1) & torch.isfinite(r_in)
                         & (a_in.norm(dim=-1) > 1e-9) & (r_in > 0))
            a0 = _normalize(torch.where(finite_in[:, None], a_in, torch.tensor([0.0, 1.0, 0.0], dtype=dt, device=dev)))
            o0 = torch.where(finite_in[:, None], o_in, weighted_mean(C_pts, mask=C_mask))
            r0 = torch.where(finite_in, r_in, torch.full_like(r_in, 0.05))
            with torch.no_grad():  # arc seen around the input axis (before any restart)
                arc = angular_coverage(C_pts.detach(), a0.detach(), o0.detach(), C_mask)
            if reinit:
                r_in = cylinder_residuals(C_pts, a0, o0, r0)
                w_in = _reinit_weights(r_in, _masked_abs_median(r_in, C_mask), finite_in)
                med_in = _masked_abs_median(r_in.detach(), C_mask)
                cf = weighted_mean(C_pts, w_in, mask=C_mask)
                Ba = tangent_basis(a0)
                ctr, rf = fit_circle((C_pts - cf[:, None]) @ Ba, w_in, mask=C_mask)
                of = cf + (Ba @ ctr[..., None])[..., 0]
                with torch.no_grad():
                    med_f = _masked_abs_median(cylinder_residuals(C_pts.detach(), a0.detach(), of.detach(), rf.detach()), C_mask)
                    use_f = ((med_f < reinit_ratio * med_in) | ~finite_in) & torch.isfinite(rf) & (rf > 0) & (rf < max_radius)
                o0 = torch.where(use_f[:, None], of, o0)
                r0 = torch.where(use_f, rf, r0)
            act = ok_pts[SP:] & finite_in & (arc >= min_arc)
            a_r, o_r, R_r, info = refine_cylinders(C_pts, C_mask, a0, o0, r0, act, iterations=iterations, mode=mode,
                                                   loss=loss, loss_k=loss_k, scale=scale, sigma_model=sigma_model,
                                                   lr=lr, damping=damping, tol=tol, scale_cap=scale_cap, cos_min=cos_min)
            with torch.no_grad():
                turn = torch.acos((a_r.detach() * a0.detach()).sum(-1).abs().clamp(max=1.0))
                arc_r = angular_coverage(C_pts.detach(), a_r.detach(), o_r.detach(), C_mask)
            good = (act & torch.isfinite(a_r).all(-1) & torch.isfinite(o_r).all(-1) & torch.isfinite(R_r)
                    & (R_r > 0) & (R_r < max_radius) & (turn <= max_turn) & (arc_r >= min_arc))
            # heights over all pixels of each cylinder segment (full resolution, differentiable)
            cs = seg_all
            xyz = fetch(pix_all)
            a_h = torch.where(good[:, None], a_r, a0)
            o_h = torch.where(good[:, None], o_r, o0)
            tt = ((xyz - o_h[cs]) * a_h[cs]).sum(-1)
            nc = S - SP
            big = torch.finfo(dt).max
            hmin = torch.full((nc,), big, dtype=dt, device=dev).scatter_reduce(0, cs, tt, "amin")
            hmax = torch.full((nc,), -big, dtype=dt, device=dev).scatter_reduce(0, cs, tt, "amax")
            hgood = (hmin < hmax)
            height = torch.stack([torch.where(hgood, hmin, torch.zeros_like(hmin)), torch.where(hgood, hmax, torch.zeros_like(hmax))], -1)
            results_c = (a_r, o_r, R_r, height, info, good, act, arc)

        # ---- python bookkeeping (one sync)
        nfit_l = nfit.tolist()
        if results_p is not None:
            n_r, d_r, info, good, act = results_p
            gl, cl, rl = good.tolist(), info["converged"].tolist(), info["rms"].tolist()
            n_r, d_r = n_r.unbind(0), d_r.unbind(0)
            for j, (b, i) in enumerate(planes):
                ex = {"converged": bool(cl[j] and gl[j]), "degenerate": not gl[j], "rms": float(rl[j]) if gl[j] else -1.0,
                      "n_fit": int(nfit_l[j])}
                if gl[j]:
                    params = dict(segmentation[b].segments[i].params)
                    params.update(normal=n_r[j], d=d_r[j])
                else:
                    params = dict(segmentation[b].segments[i].params)
                out_extra[(b, i)] = (params, ex)
        if results_c is not None:
            a_r, o_r, R_r, height, info, good, act, arc = results_c
            gl, cl, rl, al = good.tolist(), info["converged"].tolist(), info["rms"].tolist(), arc.tolist()
            a_r, o_r, R_r, height = a_r.unbind(0), o_r.unbind(0), R_r.unbind(0), height.unbind(0)
            for j, (b, i) in enumerate(cyls):
                ex = {"converged": bool(cl[j] and gl[j]), "degenerate": not gl[j], "rms": float(rl[j]) if gl[j] else -1.0,
                      "n_fit": int(nfit_l[SP + j]), "arc": float(al[j])}
                params = dict(segmentation[b].segments[i].params)
                if gl[j]:
                    params.update(axis=a_r[j], origin=o_r[j], radius=R_r[j], height=height[j])
                out_extra[(b, i)] = (params, ex)

    out = []
    ms = (time.perf_counter() - t0) * 1e3
    for b, res in enumerate(segmentation):
        segs = []
        for i, s in enumerate(res.segments):
            if (b, i) in out_extra:
                params, ex = out_extra[(b, i)]
                segs.append(replace(s, params=params, extra={**(s.extra or {}), **ex}))
            else:
                segs.append(replace(s, extra=dict(s.extra or {})))
        meta = dict(res.meta or {})
        meta["refine_ms"] = ms
        out.append(SegmentationResult(labels=res.labels, segments=segs, normals=res.normals, meta=meta))
    return out


def _reinit_weights(r: Tensor, med: Tensor, finite_in: Tensor) -> Tensor:
    """Cauchy weights of the input model's residuals (scale 2.5 x 1.4826 MAD) for the closed-form
    restart, so gross outliers of the segment do not spoil it; all ones where the input is unusable."""
    s = (2.5 * 1.4826 * med).clamp_min(1e-6)[:, None]
    w = 1.0 / (1.0 + (r / s) ** 2)
    return torch.where(finite_in[:, None] & torch.isfinite(w), w, torch.ones_like(w))


def _masked_abs_median(r: Tensor, mask: Tensor) -> Tensor:
    from .losses import masked_median

    return masked_median(r.abs(), mask)


def primitive_residuals(
    frames: Frames,
    segmentation: Sequence[SegmentationResult],
    max_points: int = 1024,
    seed: int = 0,
    classes: Sequence[SurfaceClass] = (SurfaceClass.PLANE, SurfaceClass.CYLINDER),
) -> tuple[Tensor, Tensor, Tensor, list[tuple[int, int]]]:
    """Point-to-primitive residuals of the segments' points (e.g. to refined primitives), batched.

    The learning signal of "planarity / cylindricity": differentiable w.r.t. the depth and K
    (through the points) and w.r.t. the primitive parameters.

    Args:
        frames: ``B`` frames.
        segmentation: ``B`` results (typically from :func:`refine_primitives`); segments flagged
            ``extra["degenerate"]`` are skipped.
        max_points: seeded subsample per segment (as in :func:`refine_primitives`).
        classes: which classes to include.

    Returns:
        ``r (S, N)`` signed residuals (metres), ``mask (S, N)``, ``z (S, N)`` depth of each point
        (for normalisation, e.g. ``r / z**2`` for the Kinect model), and the ``(frame, index in
        segments)`` of each row.
    """
    if not isinstance(frames, Frames):
        raise TypeError(f"frames must be env3d_torch.Frames, got {type(frames).__name__}")
    if len(segmentation) != frames.B:
        raise ValueError(f"segmentation has {len(segmentation)} results but frames has batch size {frames.B}")
    dev, dt = frames.device, frames.dtype
    rows = []
    for b, res in enumerate(segmentation):
        for i, s in enumerate(res.segments):
            c = _seg_cls(s)
            if c in classes and c in (SurfaceClass.PLANE, SurfaceClass.CYLINDER) and not (s.extra or {}).get("degenerate", False):
                rows.append((b, i))
    labels_t = torch.stack([torch.as_tensor(r.labels).to(dev).long().reshape(frames.H, frames.W) for r in segmentation])
    if not rows:
        z = torch.zeros(0, 1, dtype=dt, device=dev)
        return z, z.bool(), z, rows
    points = unproject(frames)
    seg_frame = torch.tensor([b for b, _ in rows], dtype=torch.long, device=dev)
    seg_label = torch.tensor([int(segmentation[b].segments[i].id) for b, i in rows], dtype=torch.long, device=dev)
    pts, mask, _, _ = gather_segment_points(points, labels_t, seg_frame, seg_label, max_points, seed, frames.valid)
    res_rows = []
    for j, (b, i) in enumerate(rows):
        s = segmentation[b].segments[i]
        p = s.params
        if _seg_cls(s) == SurfaceClass.PLANE:
            n = _as_param(p["normal"], dt, dev, (3,))
            d = _as_param(p["d"], dt, dev, ())
            res_rows.append(plane_residuals(pts[j:j + 1], n[None], d[None])[0])
        else:
            a = _normalize(_as_param(p["axis"], dt, dev, (3,)))
            o = _as_param(p["origin"], dt, dev, (3,))
            R = _as_param(p["radius"], dt, dev, ())
            res_rows.append(cylinder_residuals(pts[j:j + 1], a[None], o[None], R[None])[0])
    r = torch.stack(res_rows) * mask
    return r, mask, pts[..., 2], rows
