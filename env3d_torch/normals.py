"""Point normals on ordered clouds (SPEC 4.2): NNB, integral images (NIB) and PCA (NPCA).

All functions take camera-frame points ``(B, 3, H, W)`` (metres, ``0`` where invalid) and return
``(normals, valid)``: ``normals`` ``(B, 3, H, W)`` unit vectors oriented towards the camera
(``n . p < 0``), exactly ``0`` where undefined, and ``valid`` ``(B, 1, H, W)`` bool. Everything is
vectorised torch (loops only over the ``K`` mask offsets), device and dtype follow the input, and
the normals keep the autograd graph to the points (and so to depth).

NNB (eq. 6.1, with the pairing of SPEC 4.2's note)
    Summed over *all ordered* pairs of neighbours the cross products of (6.1) cancel. Here every
    pair of neighbours ``(q_i, q_j)`` of ``p`` (offsets ``o_i, o_j`` in the search mask) is
    oriented and weighted by the signed pixel-space area of the triangle ``(p, q_i, q_j)``::

        n = 1/2 sum_{i,j} (o_i x o_j) (q_i - p) x (q_j - p)

    For a plane every term points the same way (``(q_i - p) x (q_j - p)`` is ``(o_i x o_j)``
    times the true area normal), so this is an area-weighted normal. By bilinearity it equals
    ``U x V`` with ``U = sum_i du_i (q_i - p)`` and ``V = sum_i dv_i (q_i - p)``, which costs
    ``O(K)`` instead of ``O(K^2)`` per pixel. The sums run over the depth-gated neighbours only
    (``|z_q - z_p| < z_th``), so pixels next to depth edges and holes get one-sided normals. Where
    the whole mask window is inside the image, valid and within ``z_th`` of ``p`` ("clean"
    pixels, almost all of a frame), ``U`` and ``V`` are separable ramp x box filters (for
    ``s_f == s_p``), computed with strided shifts; the remaining pixels are evaluated exactly by
    gathers.
"""
from __future__ import annotations

import inspect
import math
import sys
import types
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from ._checks import check_int, check_points, check_positive
from .neighborhood import _check_valid, pad_image, search_mask, shifted

__all__ = ["normals", "normals_nnb", "normals_integral", "normals_pca", "orient_towards_camera", "METHODS"]


# --------------------------------------------------------------------------- helpers
def orient_towards_camera(n: Tensor, points: Tensor) -> Tensor:
    """Flip ``(B,3,H,W)`` vectors ``n`` so that ``n . p <= 0`` (towards the camera at the origin)."""
    s = (n * points).sum(1, keepdim=True)
    return torch.where(s > 0, -n, n)


def _finish(N: Tensor, points: Tensor, ok: Tensor, eps_rel: Tensor | float | None = None) -> tuple[Tensor, Tensor]:
    """Normalise area vectors ``N`` where ``ok`` and non-degenerate, orient, zero elsewhere."""
    nn2 = (N * N).sum(1, keepdim=True)
    ok = ok & (nn2 > 0)
    if eps_rel is not None:
        ok = ok & (nn2 > eps_rel)
    zero = torch.zeros((), dtype=N.dtype, device=N.device)
    # safe norm: gradient-free where not ok
    inv = torch.where(ok, torch.rsqrt(torch.where(ok, nn2, torch.ones_like(nn2))), zero)
    n = N * inv
    n = orient_towards_camera(n, points)
    return n, ok


def _check_common(points: Tensor, valid) -> Tensor:
    check_points(points)
    return _check_valid(valid, points)


# --------------------------------------------------------------------------- NNB
def _nnb_dense(points: Tensor, valid: Tensor, offs: list[tuple[int, int]], r: int, z_th: float) -> tuple[Tensor, Tensor]:
    """Exact gated ``U, V`` sums on the dense grid (loop over the mask's opposite pairs)."""
    B, _, H, W = points.shape
    Pp = pad_image(points, r)
    Vp = pad_image(valid, r)
    z = points[:, 2:3]
    U = torch.zeros_like(points)
    V = torch.zeros_like(points)
    half = [(du, dv) for du, dv in offs if (dv > 0) or (dv == 0 and du > 0)]
    for du, dv in half:
        q1 = shifted(Pp, r, du, dv, H, W)
        q2 = shifted(Pp, r, -du, -dv, H, W)
        g1 = shifted(Vp, r, du, dv, H, W) & ((q1[:, 2:3] - z).abs() < z_th)
        g2 = shifted(Vp, r, -du, -dv, H, W) & ((q2[:, 2:3] - z).abs() < z_th)
        d = torch.where(g1, q1 - points, 0.0) - torch.where(g2, q2 - points, 0.0)
        if du:
            U = U + du * d
        if dv:
            V = V + dv * d
    return U, V


def _nnb_sparse(points: Tensor, valid: Tensor, idx: Tensor, offs_t: Tensor, z_th: float) -> tuple[Tensor, Tensor]:
    """Exact gated ``U, V`` for the flat pixel indices ``idx`` (into ``B*H*W``) by gathers.

    Returns ``(M, 3)`` tensors.
    """
    B, _, H, W = points.shape
    HW = H * W
    Pf = points.permute(0, 2, 3, 1).reshape(B * HW, 3)
    Vf = valid.reshape(B * HW)
    b = idx // HW
    rem = idx % HW
    v = rem // W
    u = rem % W
    du = offs_t[:, 0].view(1, -1)
    dv = offs_t[:, 1].view(1, -1)
    uu = u.view(-1, 1) + du
    vv = v.view(-1, 1) + dv
    inb = (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
    nidx = b.view(-1, 1) * HW + vv.clamp(0, H - 1) * W + uu.clamp(0, W - 1)  # (M, K)
    q = Pf[nidx]  # (M, K, 3)
    p = Pf[idx].unsqueeze(1)  # (M, 1, 3)
    g = inb & Vf[nidx] & ((q[..., 2] - p[..., 2]).abs() < z_th)
    d = torch.where(g.unsqueeze(-1), q - p, 0.0)
    w_u = du.to(points.dtype).view(1, -1, 1)
    w_v = dv.to(points.dtype).view(1, -1, 1)
    U = (d * w_u).sum(1)
    V = (d * w_v).sum(1)
    return U, V


def _box_lattice_sep(Pp: Tensor, r: int, s: int, H: int, W: int) -> tuple[Tensor, Tensor]:
    """Ungated ``U = sum du q``, ``V = sum dv q`` over the lattice mask ``{(a s, b s)}`` of radius
    ``r`` (ramp x box separable filters) from the ``r``-padded points ``Pp``."""
    m = r // s
    Hp, Wp = H + 2 * r, W + 2 * r
    # horizontal ramp on all padded rows, output columns r..r+W
    A = None
    for a in range(1, m + 1):
        o = a * s
        t = Pp[..., :, r + o : r + o + W] - Pp[..., :, r - o : r - o + W]
        A = t * o if A is None else A.add_(t, alpha=o)
    # vertical box of A over rows v + b s
    U = A[..., r : r + H, :].clone()
    for b_ in range(1, m + 1):
        o = b_ * s
        U.add_(A[..., r + o : r + o + H, :]).add_(A[..., r - o : r - o + H, :])
    # vertical ramp on all padded columns
    Bv = None
    for b_ in range(1, m + 1):
        o = b_ * s
        t = Pp[..., r + o : r + o + H, :] - Pp[..., r - o : r - o + H, :]
        Bv = t * o if Bv is None else Bv.add_(t, alpha=o)
    V = Bv[..., :, r : r + W].clone()
    for a in range(1, m + 1):
        o = a * s
        V.add_(Bv[..., :, r + o : r + o + W]).add_(Bv[..., :, r - o : r - o + W])
    return U, V


def normals_nnb(
    points: Tensor,
    valid: Tensor | None = None,
    radius: int = 3,
    s_f: int = 1,
    s_p: int = 1,
    z_th: float = 0.05,
    exact: bool = False,
) -> tuple[Tensor, Tensor]:
    """NNB normals: consistently paired, area-weighted sum of neighbour cross products (eq. 6.1).

    See the module docstring for the pairing. A normal is defined where the point is valid and
    its gated neighbours span two directions (``|U x V| > 1e-6 |U| |V|``).

    Args:
        points: ``(B, 3, H, W)`` camera-frame points, metres.
        valid: ``(B, 1, H, W)`` bool (default ``z > 0``).
        radius: search radius ``r`` of the mask in pixels (Algorithm 1).
        s_f: frame step in pixels.
        s_p: point step in pixels along a frame.
        z_th: depth gate in metres (neighbours with ``|z_q - z_p| >= z_th`` are dropped).
        exact: evaluate every pixel with the dense gated loop (reference; slower).

    Returns:
        ``normals`` ``(B, 3, H, W)`` unit, towards the camera, 0 where undefined; ``valid``
        ``(B, 1, H, W)`` bool.
    """
    valid = _check_common(points, valid)
    offs_t = search_mask(radius, s_f, s_p)
    z_th = check_positive(z_th, "z_th")
    r = int(radius)
    offs = [tuple(o) for o in offs_t.tolist()]
    B, _, H, W = points.shape
    if B * H * W == 0:
        return torch.zeros_like(points), valid.clone()
    if exact:
        U, V = _nnb_dense(points, valid, offs, r, z_th)
    else:
        U, V = _nnb_fast(points, valid, offs, offs_t.to(points.device), r, int(s_f), int(s_p), z_th)
    N = torch.linalg.cross(U, V, dim=1)
    uu = (U * U).sum(1, keepdim=True)
    vv = (V * V).sum(1, keepdim=True)
    return _finish(N, points, valid, 1e-12 * uu * vv)


def _nnb_fast(points, valid, offs, offs_t, r, s_f, s_p, z_th):
    B, _, H, W = points.shape
    z = points[:, 2:3]
    # clean pixels: whole (bounding) window inside the image, valid and within z_th of p
    step = s_f if s_f == s_p else 1
    m = r // step
    rr = m * step  # effective radius of the lattice (the mask never reaches beyond it)
    if s_f != s_p:
        rr = r
    if H <= 2 * rr or W <= 2 * rr:
        return _nnb_dense(points, valid, offs, r, z_th)
    with torch.no_grad():
        zd = z.detach()
        big = torch.finfo(zd.dtype).max / 4
        zmin_in = torch.where(valid, zd, torch.full_like(zd, -big))
        k = 2 * m + 1 if s_f == s_p else 2 * r + 1
        dil = step if s_f == s_p else 1
        zmax = F.max_pool2d(zd, k, stride=1, dilation=dil)
        zmin = -F.max_pool2d(-zmin_in, k, stride=1, dilation=dil)
        clean = torch.zeros_like(valid)
        zc = zd[..., rr : H - rr, rr : W - rr]
        clean[..., rr : H - rr, rr : W - rr] = valid[..., rr : H - rr, rr : W - rr] & (zmax - zc < z_th) & (zc - zmin < z_th)
        dirty = valid & ~clean
        idx = torch.nonzero(dirty.reshape(-1)).squeeze(1)
    if s_f == s_p:
        Pp = pad_image(points, rr)
        U, V = _box_lattice_sep(Pp, rr, step, H, W)
    else:
        # ungated sums; only clean pixels use them, where all neighbours are in, valid, gated-in
        Pp = pad_image(points, r)
        U = torch.zeros_like(points)
        V = torch.zeros_like(points)
        for du, dv in offs:
            if (dv > 0) or (dv == 0 and du > 0):
                d = shifted(Pp, r, du, dv, H, W) - shifted(Pp, r, -du, -dv, H, W)
                if du:
                    U = U + du * d
                if dv:
                    V = V + dv * d
    if idx.numel():
        Us, Vs = _nnb_sparse(points, valid, idx, offs_t, z_th)
        U = _scatter_rows(U, idx, Us)
        V = _scatter_rows(V, idx, Vs)
    return U, V


def _scatter_rows(X: Tensor, idx: Tensor, rows: Tensor) -> Tensor:
    """Replace pixels ``idx`` (flat over ``B*H*W``) of ``(B,3,H,W)`` ``X`` by ``rows`` ``(M,3)``."""
    B, C, H, W = X.shape
    Xf = X.permute(0, 2, 3, 1).reshape(B * H * W, C)
    Xf = Xf.index_copy(0, idx, rows.to(X.dtype))
    return Xf.view(B, H, W, C).permute(0, 3, 1, 2)


# --------------------------------------------------------------------------- integral images
def _integral(x: Tensor) -> Tensor:
    """Zero-padded integral image in float64: ``I[..., i, j] = sum x[..., :i, :j]``."""
    I = x.to(torch.float64).cumsum(-1).cumsum(-2)
    return F.pad(I, (1, 0, 1, 0))


def _box_sum(I: Tensor, h: int, H: int, W: int) -> Tensor:
    """Sum over ``(2h+1)^2`` boxes centred at every pixel from an integral image of the image
    padded by ``h`` (so ``I`` is ``(H + 2h + 1, W + 2h + 1)``)."""
    k = 2 * h + 1
    return I[..., k : k + H, k : k + W] - I[..., 0:H, k : k + W] - I[..., k : k + H, 0:W] + I[..., 0:H, 0:W]


def normals_integral(
    points: Tensor,
    valid: Tensor | None = None,
    window: int = 7,
    depth_change_factor: float = 0.02,
) -> tuple[Tensor, Tensor]:
    """Integral-image normals (NIB, Holz et al. 2012, "average 3-D gradient").

    The points are box-averaged over ``window x window`` boxes (integral images in float64);
    the horizontal tangent is ``P(u + h) - P(u - h)`` and the vertical one ``P(v + h) - P(v - h)``
    of the smoothed points (``h = window // 2``), and ``n = t_u x t_v``. A normal is defined only
    where its whole support, the ``(4h + 1)^2`` square around ``p``, lies in the image, is valid
    and holds no depth jump (adjacent-pixel depth step ``> depth_change_factor * z``) - so there
    are none next to edges and holes.

    Args:
        points: ``(B, 3, H, W)`` metres.
        valid: ``(B, 1, H, W)`` bool (default ``z > 0``).
        window: smoothing box side in pixels (odd, ``>= 3``).
        depth_change_factor: depth-jump threshold relative to depth (PCL's
            ``max_depth_change_factor``), dimensionless.

    Returns:
        ``(normals (B,3,H,W), valid (B,1,H,W))``.
    """
    valid = _check_common(points, valid)
    window = check_int(window, "window", 3)
    if window % 2 == 0:
        raise ValueError(f"window must be odd, got {window}")
    f = check_positive(depth_change_factor, "depth_change_factor")
    B, _, H, W = points.shape
    h = window // 2
    R = 2 * h  # support half size
    if H <= 2 * R or W <= 2 * R or B * H * W == 0:
        return torch.zeros_like(points), torch.zeros_like(valid)
    z = points[:, 2:3]
    with torch.no_grad():
        zd = z.detach()
        jump = torch.zeros_like(valid)
        dzu = (zd[..., :, 1:] - zd[..., :, :-1]).abs() > f * zd[..., :, :-1]
        dzv = (zd[..., 1:, :] - zd[..., :-1, :]).abs() > f * zd[..., :-1, :]
        jump[..., :, :-1] |= dzu
        jump[..., :-1, :] |= dzv
        bad = (~valid) | jump
        Ib = _integral(pad_image(bad.to(points.dtype), R, 1.0))
        nbad = _box_sum(Ib, R, H, W)
        ok = valid & (nbad < 0.5)
        ok[..., :R, :] = False
        ok[..., H - R :, :] = False
        ok[..., :, :R] = False
        ok[..., :, W - R :] = False
    Pm = torch.where(valid, points, 0.0)
    Ip = _integral(pad_image(Pm, h + h))  # pad by R so shifted boxes stay in range
    # box sums centred at every pixel of the R-padded grid window [h, h + H + 2h)
    k = 2 * h + 1
    Hs, Ws = H + 2 * h, W + 2 * h
    S = (Ip[..., k : k + Hs, k : k + Ws] - Ip[..., 0:Hs, k : k + Ws] - Ip[..., k : k + Hs, 0:Ws] + Ip[..., 0:Hs, 0:Ws])
    S = S.to(points.dtype) / float(k * k)  # (B,3,H+2h,W+2h): smoothed point at (v-h+..)
    # S[..., i, j] is the box mean centred at original pixel (i - h, j - h)
    tu = S[..., h : h + H, 2 * h : 2 * h + W] - S[..., h : h + H, 0:W]
    tv = S[..., 2 * h : 2 * h + H, h : h + W] - S[..., 0:H, h : h + W]
    N = torch.linalg.cross(tu, tv, dim=1)
    return _finish(N, points, ok, 1e-12 * (tu * tu).sum(1, keepdim=True) * (tv * tv).sum(1, keepdim=True))


# --------------------------------------------------------------------------- PCA
def sym3_eig(C: Tensor, eps: float | None = None) -> tuple[Tensor, Tensor]:
    """Closed-form eigen decomposition pieces of symmetric 3x3 matrices.

    Args:
        C: ``(..., 6)`` unique entries ``(c00, c11, c22, c01, c02, c12)``.

    Returns:
        ``lam`` ``(..., 3)`` eigenvalues in descending order and ``e3`` ``(..., 3)`` unit
        eigenvector of the smallest one (trigonometric solution; differentiable away from
        repeated eigenvalues).
    """
    a00, a11, a22, a01, a02, a12 = C.unbind(-1)
    dt = C.dtype
    tiny = torch.finfo(dt).tiny ** 0.5 if eps is None else eps
    q = (a00 + a11 + a22) / 3
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2 * p1
    p = torch.sqrt((p2 / 6).clamp_min(tiny * tiny))
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02))
    rr = (det / (2 * p * p * p)).clamp(-1 + 1e-7 if dt == torch.float64 else -1 + 1e-6, 1 - 1e-7 if dt == torch.float64 else 1 - 1e-6)
    phi = torch.acos(rr) / 3
    l1 = q + 2 * p * torch.cos(phi)
    l3 = q + 2 * p * torch.cos(phi + 2 * math.pi / 3)
    l2 = 3 * q - l1 - l3
    lam = torch.stack([l1, l2, l3], -1)
    # eigenvector of l3: the largest cross product of two rows of (C - l3 I)
    r0 = torch.stack([a00 - l3, a01, a02], -1)
    r1 = torch.stack([a01, a11 - l3, a12], -1)
    r2 = torch.stack([a02, a12, a22 - l3], -1)
    c01 = torch.linalg.cross(r0, r1, dim=-1)
    c02 = torch.linalg.cross(r0, r2, dim=-1)
    c12 = torch.linalg.cross(r1, r2, dim=-1)
    n01 = (c01 * c01).sum(-1, keepdim=True)
    n02 = (c02 * c02).sum(-1, keepdim=True)
    n12 = (c12 * c12).sum(-1, keepdim=True)
    best = torch.where(n01 >= n02, c01, c02)
    nb = torch.maximum(n01, n02)
    best = torch.where(n12 > nb, c12, best)
    nb = torch.maximum(nb, n12)
    e3 = best * torch.rsqrt(nb.clamp_min(tiny * tiny))
    return lam, e3


def normals_pca(
    points: Tensor,
    valid: Tensor | None = None,
    radius: int = 3,
    s_f: int = 1,
    s_p: int = 1,
    z_th: float = 0.05,
    min_neighbors: int = 3,
    return_curvature: bool = False,
) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor]:
    """PCA normals (NPCA, 4.14-4.16) over the ordered, depth-gated neighbourhood incl. ``p``.

    The covariance is accumulated in coordinates relative to ``p`` (numerically safe in float32)
    and diagonalised in closed form; the normal is the eigenvector of the smallest eigenvalue.

    Args:
        points: ``(B, 3, H, W)`` metres.
        valid: ``(B, 1, H, W)`` bool (default ``z > 0``).
        radius, s_f, s_p: search mask of Algorithm 1 (pixels).
        z_th: depth gate in metres.
        min_neighbors: fewest gated neighbours (without ``p``) for a normal.
        return_curvature: also return the surface variation ``c = l3 / (l1 + l2 + l3)`` (4.17),
            ``(B, 1, H, W)``, 0 where undefined.

    Returns:
        ``(normals, valid)`` or ``(normals, valid, curvature)``.
    """
    valid = _check_common(points, valid)
    offs = search_mask(radius, s_f, s_p).tolist()
    z_th = check_positive(z_th, "z_th")
    min_neighbors = check_int(min_neighbors, "min_neighbors", 2)
    r = int(radius)
    B, _, H, W = points.shape
    Pp = pad_image(points, r)
    Vp = pad_image(valid, r)
    z = points[:, 2:3]
    cnt = torch.ones_like(z)
    s1 = torch.zeros_like(points)
    s2 = points.new_zeros(B, 6, H, W)
    for du, dv in offs:
        q = shifted(Pp, r, du, dv, H, W)
        g = shifted(Vp, r, du, dv, H, W) & ((q[:, 2:3] - z).abs() < z_th)
        d = torch.where(g, q - points, 0.0)
        cnt = cnt + g.to(points.dtype)
        s1 = s1 + d
        dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
        s2 = s2 + torch.stack([dx * dx, dy * dy, dz * dz, dx * dy, dx * dz, dy * dz], 1)
    m = s1 / cnt
    C = s2 / cnt
    mx, my, mz = m[:, 0], m[:, 1], m[:, 2]
    C = C - torch.stack([mx * mx, my * my, mz * mz, mx * my, mx * mz, my * mz], 1)
    lam, e3 = sym3_eig(C.permute(0, 2, 3, 1))
    ok = valid & (cnt >= min_neighbors + 1)
    n, ok = _finish(e3.permute(0, 3, 1, 2), points, ok)
    if not return_curvature:
        return n, ok
    tot = lam.sum(-1).unsqueeze(1)
    l3 = lam[..., 2].unsqueeze(1).clamp_min(0)
    curv = torch.where(ok & (tot > 0), l3 / torch.where(tot > 0, tot, torch.ones_like(tot)), 0.0)
    return n, ok, curv


# --------------------------------------------------------------------------- entry point
METHODS = {"nnb": normals_nnb, "integral": normals_integral, "pca": normals_pca}


def normals(frames: Any, method: str = "nnb", **overrides) -> tuple[Tensor, Tensor]:
    """Normals of a batch of frames.

    Args:
        frames: :class:`~env3d_torch.Frames` (points are unprojected from its depth and ``K``), or
            a ``(B, 3, H, W)`` points tensor (validity ``z > 0``).
        method: ``"nnb"`` (default), ``"integral"`` or ``"pca"``.
        **overrides: keyword arguments of :func:`normals_nnb` / :func:`normals_integral` /
            :func:`normals_pca` (e.g. ``radius=4``); an unknown name raises ``TypeError``.

    Returns:
        ``normals`` ``(B, 3, H, W)`` unit vectors towards the camera (0 where undefined) and
        ``valid`` ``(B, 1, H, W)`` bool. Differentiable w.r.t. ``frames.depth``.
    """
    from .frames import Frames
    from .camera import unproject

    if not isinstance(method, str) or method not in METHODS:
        raise ValueError(f"method must be one of {sorted(METHODS)}, got {method!r}")
    fn = METHODS[method]
    allowed = [p for p in inspect.signature(fn).parameters if p not in ("points", "valid", "return_curvature")]
    for k in overrides:
        if k not in allowed:
            raise TypeError(f"normals(method={method!r}) got an unexpected keyword argument {k!r}; allowed: {allowed}")
    if isinstance(frames, Frames):
        points = unproject(frames)
        valid = frames.valid
    elif isinstance(frames, Tensor):
        points = frames
        valid = None
    else:
        raise TypeError(f"frames must be Frames or a (B,3,H,W) points tensor, got {type(frames).__name__}")
    out = fn(points, valid, **overrides)
    return out[0], out[1]


class _CallableModule(types.ModuleType):
    """``env3d_torch.normals`` resolves to this module once it is imported (the package's lazy
    export and the submodule share the name); calling the module calls :func:`normals`."""

    def __call__(self, *args, **kwargs):
        return normals(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
