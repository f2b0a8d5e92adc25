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

Without autograd, frames of at least 100k pixels take a ``torch.compile`` (inductor) fast path of
the pinhole NNB (``s_f == s_p``): one dense kernel (clean mask, moments, normals) and one kernel over
16-pixel row tiles for the other pixels; same results as the eager code (see
``_nnb_pinhole_compiled``; ``ENV3D_COMPILE=0`` disables it, any compile error falls back to eager).

Every public function takes ``num_threads`` (default 1): torch's intra-op threads during the call,
restored afterwards (``None`` leaves the setting). These passes are memory-bound; on the shared
development CPU a second OpenMP thread that gets descheduled made every pass wait (5-20x slower).
"""
from __future__ import annotations

import inspect
from functools import lru_cache
import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from ._checks import check_K, check_int, check_points, check_positive
from ._compile import min_pixels as _min_pixels
from .neighborhood import _check_valid, _threads, gated_shifts, pad_image, search_mask, shifted

__all__ = ["normals", "normals_nnb", "normals_integral", "normals_pca", "orient_towards_camera", "METHODS"]


# --------------------------------------------------------------------------- helpers
def orient_towards_camera(n: Tensor, points: Tensor) -> Tensor:
    """Flip ``(B,3,H,W)`` vectors ``n`` so that ``n . p <= 0`` (towards the camera at the origin)."""
    s = (n * points).sum(1, keepdim=True)
    return torch.where(s > 0, -n, n)


def _finish(
    N: Tensor, points: Tensor, ok: Tensor, eps_rel: Tensor | float | None = None, orient: bool = True
) -> tuple[Tensor, Tensor]:
    """Normalise area vectors ``N`` where ``ok`` and non-degenerate, orient, zero elsewhere."""
    nn2 = (N * N).sum(1, keepdim=True)
    ok = ok & (nn2 > 0)
    if eps_rel is not None:
        ok = ok & (nn2 > eps_rel)
    zero = torch.zeros((), dtype=N.dtype, device=N.device)
    # safe norm: gradient-free where not ok
    inv = torch.where(ok, torch.rsqrt(torch.where(ok, nn2, torch.ones_like(nn2))), zero)
    n = torch.where(ok, N, zero) * inv
    if orient:
        n = orient_towards_camera(n, points)
    return n, ok


def _check_common(points: Tensor, valid) -> Tensor:
    check_points(points)
    return _check_valid(valid, points)


# --------------------------------------------------------------------------- NNB
def _cross(a: Tensor, b: Tensor) -> Tensor:
    """Cross product along dim 1 of ``(B,3,H,W)`` tensors (faster than ``linalg.cross`` here)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], 1)


def _win_max(x: Tensor, n: int, s: int, dim: int) -> Tensor:
    """Max over windows of ``n`` taps ``s`` apart along ``dim`` (output shorter by ``(n-1) s``),
    by doubling (``O(log n)`` passes)."""
    L = x.shape[dim]
    w = 1
    y = x
    while 2 * w <= n:
        k = w * s
        y = torch.maximum(y.narrow(dim, 0, y.shape[dim] - k), y.narrow(dim, k, y.shape[dim] - k))
        w *= 2
    if w < n:
        k = (n - w) * s
        y = torch.maximum(y.narrow(dim, 0, y.shape[dim] - k), y.narrow(dim, k, y.shape[dim] - k))
    assert y.shape[dim] == L - (n - 1) * s
    return y


def _clean_mask(z: Tensor, valid: Tensor, r: int, s_f: int, s_p: int, z_th: float) -> tuple[Tensor, int]:
    """Pixels whose whole (bounding) mask window lies in the image, is valid and within ``z_th``
    of ``z_p``: there the depth gate keeps every neighbour and the ungated sums are exact.

    Returns ``(clean (B,1,H,W) bool, rr)`` with ``rr`` the radius of the window used.
    """
    B, _, H, W = z.shape
    sep = s_f == s_p
    step = s_f if sep else 1
    m = r // step
    rr = m * step
    clean = torch.zeros_like(valid)
    if H <= 2 * rr or W <= 2 * rr:
        return clean, rr
    with torch.no_grad():
        zd = z.detach()
        big = torch.finfo(zd.dtype).max / 4
        n = 2 * m + 1
        zmax = _win_max(_win_max(zd, n, step, 3), n, step, 2)
        zneg = torch.where(valid, -zd, big)
        zmin = -_win_max(_win_max(zneg, n, step, 3), n, step, 2)
        zc = zd[..., rr : H - rr, rr : W - rr]
        clean[..., rr : H - rr, rr : W - rr] = valid[..., rr : H - rr, rr : W - rr] & (zmax - zc < z_th) & (zc - zmin < z_th)
    return clean, rr


def _sep_moments(Zp: Tensor, r: int, s: int, H: int, W: int) -> tuple[Tensor, ...]:
    """Ungated lattice-mask moments of depth from ``Zp`` (``(B,1,H+2r,W+2r)``, padded by ``r``):
    ``a = sum du z``, ``b = sum dv z``, ``C = sum du^2 z``, ``D = sum dv^2 z``, ``E = sum du dv z``
    over offsets ``(du, dv) in {(i s, j s)}``, ``|i|, |j| <= r // s`` (ramp/box/square separable
    filters, ``O(r / s)`` passes)."""
    m = r // s
    # horizontal pass over all padded rows
    hr = hq = None
    hb = Zp[..., :, r : r + W]
    for i in range(1, m + 1):
        o = i * s
        zp_, zm_ = Zp[..., :, r + o : r + o + W], Zp[..., :, r - o : r - o + W]
        d = zp_ - zm_
        sm = zp_ + zm_
        hr = d * o if hr is None else hr.add_(d, alpha=o)
        hq = sm * (o * o) if hq is None else hq.add_(sm, alpha=o * o)
        hb = hb + sm
    # vertical pass
    c0 = slice(r, r + H)
    a = C = E = b = D = None
    for j in range(1, m + 1):
        o = j * s
        up, dn = slice(r + o, r + o + H), slice(r - o, r - o + H)
        if a is None:
            a = (hr[..., c0, :] + hr[..., up, :]).add_(hr[..., dn, :])
            C = (hq[..., c0, :] + hq[..., up, :]).add_(hq[..., dn, :])
        else:
            a.add_(hr[..., up, :]).add_(hr[..., dn, :])
            C.add_(hq[..., up, :]).add_(hq[..., dn, :])
        dr = hr[..., up, :] - hr[..., dn, :]
        E = dr * o if E is None else E.add_(dr, alpha=o)
        db = hb[..., up, :] - hb[..., dn, :]
        b = db * o if b is None else b.add_(db, alpha=o)
        sb = hb[..., up, :] + hb[..., dn, :]
        D = sb * (o * o) if D is None else D.add_(sb, alpha=o * o)
    return a, b, C, D, E


def _pixel_index(idx: Tensor, H: int, W: int, offs_t: Tensor) -> tuple[Tensor, Tensor]:
    """Flat neighbour indices ``(M, K)`` (clamped) and in-image mask for flat pixels ``idx``."""
    HW = H * W
    b = idx // HW
    rem = idx % HW
    v = rem // W
    u = rem % W
    uu = u.view(-1, 1) + offs_t[:, 0].view(1, -1)
    vv = v.view(-1, 1) + offs_t[:, 1].view(1, -1)
    inb = (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
    nidx = b.view(-1, 1) * HW + vv.clamp(0, H - 1) * W + uu.clamp(0, W - 1)
    return nidx, inb


def _offset_weights(offs_t: Tensor, dtype) -> Tensor:
    du = offs_t[:, 0].to(dtype)
    dv = offs_t[:, 1].to(dtype)
    return torch.stack([du, dv, du * du, dv * dv, du * dv], 1)  # (K, 5)


def _moments_sparse(zq: Tensor, zp: Tensor, Wt: Tensor, z_th: float) -> tuple[Tensor, ...]:
    """Exact gated depth moments ``a, b, C, D, E`` and the pixel-offset determinant ``det`` of
    the gated mask (each ``(M,)``) from the neighbour depths ``zq`` ``(M, P)`` (invalid and
    outside pixels hold huge values, so they fail the gate) and the pixels' depths ``zp`` ``(M,)``.
    ``Wt`` ``(P, 5)`` holds the weights ``(du, dv, du^2, dv^2, du dv)`` per patch position (zero
    rows for positions outside the mask, e.g. the centre)."""
    dz = zq - zp.unsqueeze(1)
    g = (dz.abs() < z_th).to(zq.dtype)
    gdz = dz * g  # (dz is finite everywhere; a product is much faster than torch.where on CPU)
    M1 = gdz @ Wt  # (M, 5)
    M2 = g @ Wt[:, 2:]  # (M, 3): sum du^2 g, dv^2 g, du dv g
    a = M1[:, 0]
    b = M1[:, 1]
    C = zp * M2[:, 0] + M1[:, 2]
    D = zp * M2[:, 1] + M1[:, 3]
    E = zp * M2[:, 2] + M1[:, 4]
    det = M2[:, 0] * M2[:, 1] - M2[:, 2] * M2[:, 2]
    return a, b, C, D, E, det


@lru_cache(maxsize=32)
def _patch_weights(offs: tuple[tuple[int, int], ...], n: int, step: int, dtype, device) -> Tensor:
    """``(n*n, 5)`` moment weights of the patch grid positions (offsets ``(j - n//2) step``,
    ``(i - n//2) step``); rows of positions outside the mask are zero."""
    m = n // 2
    inmask = set(offs)
    rows = []
    for i in range(n):
        for j in range(n):
            du, dv = (j - m) * step, (i - m) * step
            rows.append((du, dv, du * du, dv * dv, du * dv) if (du, dv) in inmask else (0, 0, 0, 0, 0))
    return torch.tensor(rows, dtype=dtype, device=device)


def _patches(zgate: Tensor, r: int, n: int, step: int, H: int, W: int) -> Tensor:
    """Strided view ``(B, H, W, n, n)`` of the ``r``-padded ``zgate``: the ``n x n`` lattice patch
    (step ``step``) centred at every pixel (no copy)."""
    B = zgate.shape[0]
    zg = zgate.contiguous()
    Wp = zg.shape[-1]
    half = (n // 2) * step
    off = zg.storage_offset() + (r - half) * Wp + (r - half)
    return zg.as_strided((B, H, W, n, n), (zg.stride(0), Wp, 1, step * Wp, step), off)


def _compose_unit(a, b, C, D, E, fx, fy, xu, yv, out: Tensor | None = None, keep: Tensor | None = None):
    """Unit NNB normals (towards the camera) from the depth moments.

    ``xu = u - cx``, ``yv = v - cy`` (pixels). The area vector scaled by ``fx fy`` is
    ``(fx t1, fy t2, t3 - xu t1 - yv t2)`` with ``t1 = E b - D a``, ``t2 = E a - C b``,
    ``t3 = C D - E^2`` (and ``n . p`` has the sign of ``t3``). Works on ``(B,1,h,W)`` maps and on
    ``(M,)`` vectors. Returns ``(n1, n2, nz, good)``; with ``out`` (a ``(B,3,h,W)`` view, no-grad
    only) the unit normals, zeroed where not ``keep & good``, are written there instead.
    """
    t1 = E * b - D * a
    t2 = E * a - C * b
    t3 = torch.addcmul(C * D, E, E, value=-1)
    n1 = fx * t1
    n2 = fy * t2
    nz = torch.addcmul(torch.addcmul(t3, xu, t1, value=-1), yv, t2, value=-1)
    nn2 = torch.addcmul(torch.addcmul(n1 * n1, n2, n2), nz, nz)
    good = nn2 > 0
    m = good if keep is None else keep & good
    # masks as products (all operands finite): much faster than torch.where on CPU
    inv = torch.rsqrt(nn2.clamp_min(torch.finfo(nn2.dtype).tiny)) * m
    inv = -torch.copysign(inv, t3)  # towards the camera: n . p = z t3 / (fx fy) < 0
    if out is not None:
        torch.mul(n1, inv, out=out[:, 0:1])
        torch.mul(n2, inv, out=out[:, 1:2])
        torch.mul(nz, inv, out=out[:, 2:3])
        return None, None, None, m
    return n1 * inv, n2 * inv, nz * inv, m


_POOL: list = []


def _strip_pool():
    """Opt-in worker threads for the NNB strips (env ``ENV3D_NORMALS_WORKERS``, default 1 = off).
    Each worker runs single-threaded torch ops on its own strips, so a worker that gets descheduled
    does not stall the others (unlike an OpenMP team). On the loaded 2-core development VM one
    worker was fastest (33.9 vs 37.1 ms with 2); try 2 on an idle multi-core machine."""
    import os

    n = int(os.environ.get("ENV3D_NORMALS_WORKERS", 1))
    if n <= 1:
        return None
    if not _POOL or _POOL[0][0] != n:
        from concurrent.futures import ThreadPoolExecutor

        _POOL[:] = [(n, ThreadPoolExecutor(max_workers=n, thread_name_prefix="env3d-nnb"))]
    return _POOL[0][1]


# --------------------------------------------------------------------------- NNB, compiled fast path
# No-grad re-implementation of the pinhole NNB path for ``s_f == s_p`` on large frames, run through
# torch.compile (inductor; see env3d_torch/_compile.py for the guards and the eager fallback).
# Invalid pixels and the padding hold NaN, which fails every depth comparison, so the kernels need no
# validity inputs. Masks leave the kernels as float 0/1 maps (inductor's bool stores are slow on CPU).
_LANES = 16  # pixels per tile of the edge pass (one AVX-512 float vector)


def _compose_masked(a, b, C, D, E, fx, fy, xu, yv, keepf):
    """:func:`_compose_unit` with a float ``keepf`` mask; returns ``(n1, n2, nz, okf)`` (okf float)."""
    t1 = E * b - D * a
    t2 = E * a - C * b
    t3 = C * D - E * E
    n1 = fx * t1
    n2 = fy * t2
    nz = t3 - xu * t1 - yv * t2
    nn2 = n1 * n1 + n2 * n2 + nz * nz
    okf = torch.where(nn2 > 0, keepf, 0.0)
    inv = -torch.copysign(torch.rsqrt(nn2.clamp_min(torch.finfo(nn2.dtype).tiny)) * okf, t3)
    return n1 * inv, n2 * inv, nz * inv, okf


def _nnb_dense_kernel(zs: Tensor, zc: Tensor, fx: Tensor, fy: Tensor, xu: Tensor, yv: Tensor,
                      rr: int, s: int, z_th: float):
    """Clean mask, ungated separable moments and unit normals of one frame.

    ``zs`` ``(1,1,H+2rr,W+2rr)`` depth padded by ``rr`` (NaN where invalid or outside), ``zc`` its
    ``(1,1,H,W)`` interior, ``xu``/``yv`` ``(1,1,H,W)`` maps ``u - cx``/``v - cy``. Returns
    ``(n1, n2, n3, okf, needf, tiles)``: unit normal components (0 where not clean), ``okf`` clean
    and non-degenerate, ``needf`` valid but not clean (the pixels the edge pass must evaluate),
    ``tiles`` ``(1,1,H,ceil(W/16))`` whether a 16-pixel row tile holds such a pixel.
    """
    m = rr // s
    big = torch.finfo(zs.dtype).max / 4
    nan = zs != zs  # isnan (vectorises in inductor; torch.isnan does not)
    zhi = torch.where(nan, big, zs)
    zlo = torch.where(nan, big, -zs)
    zp = torch.where(nan, 0.0, zs)
    H, W = zc.shape[-2:]
    hmax, hmin, hb = zhi[..., rr : rr + W], zlo[..., rr : rr + W], zp[..., rr : rr + W]
    hr = hq = None
    for i in range(1, m + 1):
        o = i * s
        hmax = torch.maximum(torch.maximum(hmax, zhi[..., rr + o : rr + o + W]), zhi[..., rr - o : rr - o + W])
        hmin = torch.maximum(torch.maximum(hmin, zlo[..., rr + o : rr + o + W]), zlo[..., rr - o : rr - o + W])
        zr_, zl_ = zp[..., rr + o : rr + o + W], zp[..., rr - o : rr - o + W]
        d = zr_ - zl_
        sm = zr_ + zl_
        hr = d * o if hr is None else hr + d * o
        hq = sm * (o * o) if hq is None else hq + sm * (o * o)
        hb = hb + sm
    c0 = slice(rr, rr + H)
    vmax, vmin = hmax[..., c0, :], hmin[..., c0, :]
    a, C = hr[..., c0, :], hq[..., c0, :]
    b = D = E = None
    for j in range(1, m + 1):
        o = j * s
        up, dn = slice(rr + o, rr + o + H), slice(rr - o, rr - o + H)
        vmax = torch.maximum(torch.maximum(vmax, hmax[..., up, :]), hmax[..., dn, :])
        vmin = torch.maximum(torch.maximum(vmin, hmin[..., up, :]), hmin[..., dn, :])
        a = a + hr[..., up, :] + hr[..., dn, :]
        C = C + hq[..., up, :] + hq[..., dn, :]
        t = (hr[..., up, :] - hr[..., dn, :]) * o
        E = t if E is None else E + t
        t = (hb[..., up, :] - hb[..., dn, :]) * o
        b = t if b is None else b + t
        t = (hb[..., up, :] + hb[..., dn, :]) * (o * o)
        D = t if D is None else D + t
    cnan = zc != zc
    validf = torch.where(cnan, 0.0, 1.0)
    z0 = torch.where(cnan, 0.0, zc)
    cleanf = torch.where((vmax - z0 < z_th) & (z0 + vmin < z_th), validf, 0.0)
    n1, n2, n3, okf = _compose_masked(a, b, C, D, E, fx, fy, xu, yv, cleanf)
    needf = validf - cleanf
    nk = -(-W // _LANES)
    tiles = F.pad(needf, (0, nk * _LANES - W)).view(1, 1, H, nk, _LANES).amax(-1)
    return n1, n2, n3, okf, needf, tiles


def _nnb_patch_kernel(P: Tensor, xu: Tensor, yv: Tensor, fx: Tensor, fy: Tensor, rr: int, offs, z_th: float):
    """Exact depth-gated NNB normals of tiles of ``_LANES`` consecutive pixels of one image row.

    ``P`` ``(T, 2rr+1, _LANES+2rr)`` NaN-padded depth patches around the tiles, ``xu``/``yv``
    ``(T, _LANES)``. Returns ``(T, 4, _LANES)``: unit normal and the float ok flag (gated offsets
    span two directions and the normal is non-degenerate)."""
    zp = P[:, rr, rr : rr + _LANES]
    acc: list = [None] * 8
    for du, dv in offs:
        dz = P[:, rr + dv, rr + du : rr + du + _LANES] - zp
        gm = dz.abs() < z_th
        g = torch.where(gm, 1.0, 0.0)
        gdz = torch.where(gm, dz, 0.0)
        terms = (du * gdz, dv * gdz, (du * du) * gdz, (dv * dv) * gdz, (du * dv) * gdz,
                 (du * du) * g, (dv * dv) * g, (du * dv) * g)
        acc = [t if x is None else x + t for x, t in zip(acc, terms)]
    a, b, C2, D2, E2, m20, m02, m11 = acc
    z0 = torch.where(zp != zp, 0.0, zp)
    keep = torch.where(m20 * m02 - m11 * m11 > 0.5, 1.0, 0.0)
    n1, n2, n3, okf = _compose_masked(a, b, z0 * m20 + C2, z0 * m02 + D2, z0 * m11 + E2, fx, fy, xu, yv, keep)
    return torch.stack([n1, n2, n3, okf], 1)


@lru_cache(maxsize=8)
def _pixel_maps(H: int, W: int, cx: float, cy: float, dtype, device) -> tuple[Tensor, Tensor]:
    """Contiguous ``(1,1,H,W)`` maps ``u - cx`` and ``v - cy``."""
    u = torch.arange(W, dtype=dtype, device=device) - cx
    v = torch.arange(H, dtype=dtype, device=device) - cy
    return u.view(1, 1, 1, W).expand(1, 1, H, W).contiguous(), v.view(1, 1, H, 1).expand(1, 1, H, W).contiguous()


def _nnb_pinhole_compiled(z: Tensor, valid: Tensor, K: Tensor, offs, r: int, s: int, z_th: float):
    """Compiled no-grad :func:`_nnb_pinhole` for ``s_f == s_p == s``: one dense kernel per frame
    (clean mask + separable moments + normals) and one kernel over the 16-pixel row tiles that
    hold the other valid pixels (edges, holes, border), evaluated exactly with the depth gate
    (only those pixels are written back).
    Returns ``None`` when a kernel is unavailable (the caller then runs the eager path)."""
    from ._compile import call_compiled

    B, _, H, W = z.shape
    dt, dev = z.dtype, z.device
    rr = (r // s) * s
    Hp, Wp = H + 2 * rr, W + 2 * rr
    front = _LANES  # margin so that every tile's patch lies inside the flat buffer
    L = front + Hp * Wp + _LANES
    L += (-L) % _LANES
    offs = tuple((int(du), int(dv)) for du, dv in offs)
    N = z.new_empty(B, 3, H, W)
    ok = torch.empty(B, 1, H, W, dtype=torch.bool, device=dev)
    Kc = K.detach().to("cpu", torch.float64)
    lane = torch.arange(_LANES, device=dev)
    nan = float("nan")
    nan_t = torch.tensor(nan, dtype=dt, device=dev)
    nk = -(-W // _LANES)
    nst = L - (2 * rr * Wp + _LANES + 2 * rr) + 1
    for i in range(B):
        fx, fy, cx, cy = (float(Kc[i, 0, 0]), float(Kc[i, 1, 1]), float(Kc[i, 0, 2]), float(Kc[i, 1, 2]))
        xum, yvm = _pixel_maps(H, W, cx, cy, dt, dev)
        fxt = torch.tensor(fx, dtype=dt, device=dev)
        fyt = torch.tensor(fy, dtype=dt, device=dev)
        Zf = torch.full((L,), nan, dtype=dt, device=dev)
        zs = Zf[front : front + Hp * Wp].view(1, 1, Hp, Wp)
        zc = zs[..., rr : rr + H, rr : rr + W]
        torch.where(valid[i : i + 1], z[i : i + 1], nan_t, out=zc)
        Zv = Zf.as_strided((nst, 2 * rr + 1, _LANES + 2 * rr), (1, Wp, 1))
        out = call_compiled("nnb_dense", (H, W, dt, dev, rr, s, z_th), _nnb_dense_kernel,
                            zs, zc, fxt, fyt, xum, yvm, rr, s, z_th)
        if out is None:
            return None
        n1, n2, n3, okf, needf, tflag = out
        N[i, 0:1].copy_(n1[0])
        N[i, 1:2].copy_(n2[0])
        N[i, 2:3].copy_(n3[0])
        torch.gt(okf[0], 0.5, out=ok[i])
        tix = torch.nonzero(tflag.view(-1)).squeeze(1)  # row tiles (v, k) that hold edge pixels
        if tix.numel() == 0:
            continue
        tv = tix // nk
        tu0 = (tix - tv * nk) * _LANES  # first column of the tile
        P = Zv[front + tv * Wp + tu0]  # (T, 2rr+1, LANES+2rr) patches (rows v-rr..v+rr)
        uq = tu0.view(-1, 1) + lane  # (T, LANES) columns (>= W: junk lanes, never written)
        xq = uq.to(dt) - cx
        yq = (tv.to(dt).view(-1, 1) - cy).expand_as(xq).contiguous()
        torch._dynamo.maybe_mark_dynamic(P, 0)
        torch._dynamo.maybe_mark_dynamic(xq, 0)
        torch._dynamo.maybe_mark_dynamic(yq, 0)
        res = call_compiled("nnb_patch", (dt, dev, rr, z_th, offs), _nnb_patch_kernel,
                            P, xq, yq, fxt, fyt, rr, offs, z_th)
        if res is None:
            return None
        inimg = uq < W
        pix = tv.view(-1, 1) * W + uq.clamp(max=W - 1)  # (T, LANES) flat pixel index
        sel = inimg & (needf.view(-1)[pix] > 0.5)
        pix = pix[sel]
        vals = res.permute(0, 2, 1)[sel]  # (M, 4)
        N[i].view(3, -1)[:, pix] = vals[:, :3].t()
        ok[i].view(-1)[pix] = vals[:, 3] > 0.5
    return N, ok


def _check_compile(compile) -> bool | None:
    if compile is not None and not isinstance(compile, bool):
        raise TypeError(f"compile must be None, True or False, got {compile!r}")
    return compile


def _nnb_pinhole(z: Tensor, valid: Tensor, K: Tensor, offs, offs_t: Tensor, r: int, s_f: int, s_p: int, z_th: float,
                 strip_rows: int | None = None, compile: bool | None = None):
    """Unit NNB normals from depth with pinhole intrinsics (single-channel filters).

    With rays ``r(u, v) = ((u - cx)/fx, (v - cy)/fy, 1)`` affine in the pixel, ``q_o - p`` is linear
    in the neighbour depths, and ``U x V`` reduces to the five depth moments ``a, b, C, D, E``::

        n1 = (E b - D a) / fy,  n2 = (E a - C b) / fx,  n3 = (C D - E^2) / (fx fy)
        N  = (n1, n2, n3 - x n1 - y n2),     n . p = z n3

    Clean pixels are processed in strips of ``strip_rows`` rows (intermediates stay in the CPU
    cache: the passes are memory-bound), the others by one gather.

    Returns ``(normals (B,3,H,W) unit or 0, ok (B,1,H,W))``.
    """
    B, _, H, W = z.shape
    dt = z.dtype
    grad = torch.is_grad_enabled() and (z.requires_grad or K.requires_grad)
    if (compile is not False and not grad and s_f == s_p and H > 2 * r and W > 2 * r
            and (compile is True or H * W >= _min_pixels())):
        out = _nnb_pinhole_compiled(z.detach(), valid, K, offs, r, s_f, z_th)
        if out is not None:
            return out
    clean, rr = _clean_mask(z, valid, r, s_f, s_p, z_th)
    with torch.no_grad():
        idx = torch.nonzero((valid & ~clean).reshape(-1)).squeeze(1)
    fx = K[:, 0, 0].view(B, 1, 1, 1).to(dt)
    fy = K[:, 1, 1].view(B, 1, 1, 1).to(dt)
    cx = K[:, 0, 2].view(B, 1, 1, 1).to(dt)
    cy = K[:, 1, 2].view(B, 1, 1, 1).to(dt)
    xu = torch.arange(W, device=z.device, dtype=dt).view(1, 1, 1, W) - cx
    yv = torch.arange(H, device=z.device, dtype=dt).view(1, 1, H, 1) - cy
    N = z.new_empty(B, 3, H, W) if s_f == s_p else z.new_zeros(B, 3, H, W)  # the strips write every pixel
    ok = clean.clone()
    if s_f == s_p:
        Zp = pad_image(z, rr)
        h = strip_rows or 64

        def strip(task):
            i, y0 = task
            bs = slice(i, i + 1)
            hh = min(h, H - y0)
            rows = slice(y0, y0 + hh)
            a, b, C, D, E = _sep_moments(Zp[bs, :, y0 : y0 + hh + 2 * rr, :], rr, s_f, hh, W)
            args = (a, b, C, D, E, fx[bs], fy[bs], xu[bs] if xu.shape[0] > 1 else xu, yv[bs, :, rows, :])
            if grad:
                n1, n2, n3, m = _compose_unit(*args, keep=clean[bs, :, rows, :])
                N[bs, :, rows, :] = torch.cat([n1, n2, n3], 1)
            else:
                _, _, _, m = _compose_unit(*args, out=N[bs, :, rows, :], keep=clean[bs, :, rows, :])
            ok[bs, :, rows, :] = m

        # strips of h rows of one frame at a time: the intermediates stay in the CPU cache; without
        # autograd they run on worker threads (disjoint outputs, torch ops release the GIL)
        tasks = [(i, y0) for i in range(B) for y0 in range(0, H, h)]
        pool = _strip_pool() if not grad and len(tasks) > 1 else None
        if pool is None:
            for t in tasks:
                strip(t)
        else:
            list(pool.map(strip, tasks))
    else:
        Zp = pad_image(z, r)
        a = torch.zeros_like(z)
        b, C, D, E = (torch.zeros_like(z) for _ in range(4))
        for du, dv in offs:
            q = shifted(Zp, r, du, dv, H, W)
            if du:
                a = a + du * q
                C = C + (du * du) * q
            if dv:
                b = b + dv * q
                D = D + (dv * dv) * q
            if du and dv:
                E = E + (du * dv) * q
        n1, n2, n3, ok = _compose_unit(a, b, C, D, E, fx, fy, xu, yv, keep=clean)
        N = torch.cat([n1, n2, n3], 1)
    if idx.numel():
        far = torch.finfo(dt).max / 4
        zgate = pad_image(torch.where(valid, z, far), r, far)
        step = s_f if s_f == s_p else 1
        n = 2 * (r // step) + 1
        Pt = _patches(zgate, r, n, step, H, W)
        Wt = _patch_weights(tuple(offs), n, step, dt, z.device)
        HW = H * W
        bi = idx // HW
        hw = idx % HW
        vi, ui = hw // W, hw % W
        zp = z.reshape(-1)[idx]
        chunk = 16384  # bounded (chunk, n*n) temporaries: they stay in the CPU cache for any batch size
        parts = [_moments_sparse(Pt[bi[c : c + chunk], vi[c : c + chunk], ui[c : c + chunk]].reshape(-1, n * n), zp[c : c + chunk], Wt, z_th)
                 for c in range(0, idx.numel(), chunk)]
        sa, sb, sC, sD, sE, det = (torch.cat(t) if len(parts) > 1 else t[0] for t in zip(*parts))
        xs = xu.reshape(B, W)[bi, hw % W]
        ys = yv.reshape(B, H)[bi, hw // W]
        n1, n2, n3, m = _compose_unit(sa, sb, sC, sD, sE, fx.view(B)[bi], fy.view(B)[bi], xs, ys, keep=det > 0.5)
        vals = torch.stack([n1, n2, n3], 1)  # (M, 3)
        flat3 = (bi * (3 * HW) + hw).unsqueeze(0) + (torch.arange(3, device=z.device) * HW).unsqueeze(1)  # (3, M)
        if grad:
            N = N.reshape(-1).index_put((flat3.reshape(-1),), vals.t().reshape(-1)).view(B, 3, H, W)
        else:
            N.view(-1).index_put_((flat3.reshape(-1),), vals.t().reshape(-1))
        ok.view(-1)[idx] = m
    return N, ok


def _nnb_dense(points: Tensor, valid: Tensor, offs: list[tuple[int, int]], r: int, z_th: float):
    """Exact gated ``U, V`` sums and gated-offset determinant on the dense grid (reference)."""
    z = points[:, 2:3]
    U = torch.zeros_like(points)
    V = torch.zeros_like(points)
    m2 = [torch.zeros_like(z) for _ in range(3)]
    for du, dv, q, g in gated_shifts(points, valid, offs, r, z_th):
        d = torch.where(g, q - points, 0.0)
        gf = g.to(points.dtype)
        if du:
            U = U + du * d
        if dv:
            V = V + dv * d
        m2[0] = m2[0] + du * du * gf
        m2[1] = m2[1] + dv * dv * gf
        m2[2] = m2[2] + du * dv * gf
    det = m2[0] * m2[1] - m2[2] * m2[2]
    return U, V, det > 0.5


def _nnb_sparse(points: Tensor, valid: Tensor, idx: Tensor, offs_t: Tensor, z_th: float):
    """Exact gated ``U, V`` ``(M, 3)`` and offset-determinant test ``(M,)`` for flat pixels ``idx``."""
    B, _, H, W = points.shape
    Pf = points.permute(0, 2, 3, 1).reshape(-1, 3)
    vf = valid.reshape(-1)
    nidx, inb = _pixel_index(idx, H, W, offs_t)
    zf = points[:, 2].reshape(-1)
    p = Pf[idx]  # (M, 3)
    g = inb & vf[nidx] & ((zf[nidx] - p[:, 2:3]).abs() < z_th)
    gf = g.to(points.dtype)
    Wt = _offset_weights(offs_t, points.dtype)
    gw = gf.unsqueeze(-1) * Wt[:, :2].unsqueeze(0)  # (M, K, 2)
    q = Pf[nidx]  # (M, K, 3)
    UV = torch.einsum("mkc,mkj->mjc", q, gw) - gw.sum(1).unsqueeze(-1) * p.unsqueeze(1)  # (M, 2, 3)
    M2 = gf @ Wt[:, 2:]
    det = M2[:, 0] * M2[:, 1] - M2[:, 2] * M2[:, 2]
    return UV[:, 0], UV[:, 1], det > 0.5


def _nnb_generic(points, valid, offs, offs_t, r, s_f, s_p, z_th):
    """``U, V`` for arbitrary organised points: ungated separable sums on clean pixels, gathers
    elsewhere."""
    B, _, H, W = points.shape
    clean, rr = _clean_mask(points[:, 2:3], valid, r, s_f, s_p, z_th)
    with torch.no_grad():
        idx = torch.nonzero((valid & ~clean).reshape(-1)).squeeze(1)
    if s_f == s_p:
        U, V = _box_lattice_sep(pad_image(points, rr), rr, s_f, H, W)
    else:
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
    ok = clean.clone()
    if idx.numel():
        Us, Vs, oks = _nnb_sparse(points, valid, idx, offs_t, z_th)
        U = _scatter_rows(U, idx, Us)
        V = _scatter_rows(V, idx, Vs)
        ok.view(-1)[idx] = oks
    return U, V, ok


def _box_lattice_sep(Pp: Tensor, r: int, s: int, H: int, W: int) -> tuple[Tensor, Tensor]:
    """Ungated ``U = sum du q``, ``V = sum dv q`` over the lattice mask ``{(a s, b s)}`` of radius
    ``r`` (ramp x box separable filters) from the ``r``-padded points ``Pp``."""
    m = r // s
    A = None
    for a in range(1, m + 1):
        o = a * s
        t = Pp[..., :, r + o : r + o + W] - Pp[..., :, r - o : r - o + W]
        A = t * o if A is None else A.add_(t, alpha=o)
    U = A[..., r : r + H, :].clone()
    for b_ in range(1, m + 1):
        o = b_ * s
        U.add_(A[..., r + o : r + o + H, :]).add_(A[..., r - o : r - o + H, :])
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
    K: Tensor | None = None,
    exact: bool = False,
    compile: bool | None = None,
    num_threads: int | None = 1,
) -> tuple[Tensor, Tensor]:
    """NNB normals: consistently paired, area-weighted sum of neighbour cross products (eq. 6.1).

    See the module docstring for the pairing. A normal is defined where the point is valid and
    its depth-gated neighbours are not all on one image line through ``p`` (so they span two
    directions).

    Args:
        points: ``(B, 3, H, W)`` camera-frame points, metres.
        valid: ``(B, 1, H, W)`` bool (default ``z > 0``).
        radius: search radius ``r`` of the mask in pixels (Algorithm 1). Default 3 (7x7 window).
        s_f: frame step in pixels (default 1).
        s_p: point step in pixels along a frame (default 1).
        z_th: depth gate in metres (neighbours with ``|z_q - z_p| >= z_th`` are dropped).
        K: optional ``(B, 3, 3)`` intrinsics the points were unprojected with (zero skew): then the
            single-channel depth formulation is used (same result, about 3x less work).
        exact: evaluate every pixel with the dense gated loop (reference; slower).
        compile: the ``torch.compile`` fast path of the pinhole formulation (same normals; only
            without autograd and for ``s_f == s_p``): ``None`` (default) for frames of at least
            100k pixels (``ENV3D_COMPILE_MIN_PIXELS``), ``True`` for any frame size, ``False``
            never. The first call per shape compiles (~10 s with inductor's disk cache, up to a
            minute cold), so it pays off for streams of frames, not for a few one-off calls.
            ``ENV3D_COMPILE=0`` disables it everywhere.

    Returns:
        ``normals`` ``(B, 3, H, W)`` unit, towards the camera, 0 where undefined; ``valid``
        ``(B, 1, H, W)`` bool.
    """
    with _threads(num_threads):
        valid = _check_common(points, valid)
        offs_t = search_mask(radius, s_f, s_p)
        z_th = check_positive(z_th, "z_th")
        compile = _check_compile(compile)
        r = int(radius)
        offs = [tuple(o) for o in offs_t.tolist()]
        B, _, H, W = points.shape
        if B * H * W == 0:
            return torch.zeros_like(points), valid.clone()
        offs_t = offs_t.to(points.device)
        if K is not None and not exact:
            check_K(K, "K", B)
            if bool((K[:, 0, 1] != 0).any()):
                K = None  # skewed camera: rays are not axis-aligned affine; use the generic path
        if exact:
            U, V, ok = _nnb_dense(points, valid, offs, r, z_th)
            N = _cross(U, V)
        elif K is not None:
            return _nnb_pinhole(points[:, 2:3], valid, K, offs, offs_t, r, int(s_f), int(s_p), z_th, compile=compile)
        else:
            U, V, ok = _nnb_generic(points, valid, offs, offs_t, r, int(s_f), int(s_p), z_th)
            N = _cross(U, V)
        return _finish(N, points, valid & ok)


def _nnb_depth(depth: Tensor, valid: Tensor, K: Tensor, radius: int = 3, s_f: int = 1, s_p: int = 1,
               z_th: float = 0.05, compile: bool | None = None) -> tuple[Tensor, Tensor]:
    """:func:`normals_nnb` of ``unproject(depth, K)`` computed from the depth alone."""
    from ._checks import check_depth

    check_depth(depth)
    B, _, H, W = depth.shape
    valid = _check_valid(valid, depth.expand(B, 3, H, W))
    offs_t = search_mask(radius, s_f, s_p)
    z_th = check_positive(z_th, "z_th")
    check_K(K, "K", B)
    if B * H * W == 0:
        return depth.new_zeros(B, 3, H, W), valid.clone()
    if bool((K[:, 0, 1] != 0).any()):
        from .camera import unproject_depth

        return normals_nnb(unproject_depth(depth, K), valid, radius, s_f, s_p, z_th)
    offs = [tuple(o) for o in offs_t.tolist()]
    return _nnb_pinhole(depth, valid, K, offs, offs_t.to(depth.device), int(radius), int(s_f), int(s_p), z_th,
                        compile=_check_compile(compile))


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
    num_threads: int | None = 1,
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
    with _threads(num_threads):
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
        N = _cross(tu, tv)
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
    ip = 1.0 / p
    c00, c11, c22, c01, c02, c12 = b00 * ip, b11 * ip, b22 * ip, a01 * ip, a02 * ip, a12 * ip
    det = c00 * (c11 * c22 - c12 * c12) - c01 * (c01 * c22 - c12 * c02) + c02 * (c01 * c12 - c11 * c02)
    rr = (det / 2).clamp(-1 + 1e-7 if dt == torch.float64 else -1 + 1e-6, 1 - 1e-7 if dt == torch.float64 else 1 - 1e-6)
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
    num_threads: int | None = 1,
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
    with _threads(num_threads):
        valid = _check_common(points, valid)
        offs = search_mask(radius, s_f, s_p).tolist()
        z_th = check_positive(z_th, "z_th")
        min_neighbors = check_int(min_neighbors, "min_neighbors", 2)
        r = int(radius)
        B, _, H, W = points.shape
        cnt = torch.ones_like(points[:, 2:3])
        s1 = torch.zeros_like(points)
        s2 = points.new_zeros(B, 6, H, W)
        for _, _, q, g in gated_shifts(points, valid, offs, r, z_th):
            d = torch.where(g, q - points, 0.0)
            cnt = cnt + g.to(points.dtype)
            s1 = s1 + d
            dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
            s2 = s2 + torch.stack([dx * dx, dy * dy, dz * dz, dx * dy, dx * dz, dy * dz], 1)
        m = s1 / cnt
        C = s2 / cnt
        mx, my, mz = m[:, 0], m[:, 1], m[:, 2]
        C = C - torch.stack([mx * mx, my * my, mz * mz, mx * my, mx * mz, my * mz], 1)
        ok = valid & (cnt >= min_neighbors + 1)
        # undefined pixels get a harmless matrix (distinct eigenvalues) so no NaN enters the graph
        dummy = torch.tensor([3.0, 2.0, 1.0, 0.0, 0.0, 0.0], dtype=C.dtype, device=C.device).view(1, 6, 1, 1)
        C = torch.where(ok, C, dummy)
        lam, e3 = sym3_eig(C.permute(0, 2, 3, 1))
        n, ok = _finish(e3.permute(0, 3, 1, 2), points, ok)
        if not return_curvature:
            return n, ok
        tot = lam.sum(-1).unsqueeze(1)
        l3 = lam[..., 2].unsqueeze(1).clamp_min(0)
        curv = torch.where(ok & (tot > 0), l3 / torch.where(tot > 0, tot, torch.ones_like(tot)), 0.0)
        return n, ok, curv


# --------------------------------------------------------------------------- entry point
METHODS = {"nnb": normals_nnb, "integral": normals_integral, "pca": normals_pca}


def normals(frames: Any, method: str = "nnb", num_threads: int | None = 1, **overrides) -> tuple[Tensor, Tensor]:
    """Normals of a batch of frames.

    Args:
        frames: :class:`~env3d_torch.Frames` (points are unprojected from its depth and ``K``), or
            a ``(B, 3, H, W)`` points tensor (validity ``z > 0``).
        method: ``"nnb"`` (default), ``"integral"`` or ``"pca"``.
        num_threads: torch intra-op threads while computing (restored afterwards); ``None``
            leaves torch's setting. Default 1: these passes are memory-bound, and on a shared
            CPU a second OpenMP thread that gets descheduled makes every pass wait (measured
            5-20x slower on the 2-core development machine under load).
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
    allowed = [p for p in inspect.signature(fn).parameters if p not in ("points", "valid", "return_curvature", "num_threads")]
    for k in overrides:
        if k not in allowed:
            raise TypeError(f"normals(method={method!r}) got an unexpected keyword argument {k!r}; allowed: {allowed}")
    if (method == "nnb" and isinstance(frames, Frames) and overrides.get("K", frames.K) is not None
            and not overrides.get("exact", False)):
        # pinhole NNB needs only the depth: skip the unprojection
        kw = {k: v for k, v in overrides.items() if k != "K"}
        with _threads(num_threads):
            return _nnb_depth(frames.depth, frames.valid, overrides.get("K", frames.K), **kw)
    if isinstance(frames, Frames):
        points = unproject(frames)
        valid = frames.valid
    elif isinstance(frames, Tensor):
        points = frames
        valid = None
    else:
        raise TypeError(f"frames must be Frames or a (B,3,H,W) points tensor, got {type(frames).__name__}")
    if method == "nnb" and isinstance(frames, Frames):
        overrides.setdefault("K", frames.K)
    with _threads(num_threads):
        out = fn(points, valid, num_threads=None, **overrides)
    return out[0], out[1]
