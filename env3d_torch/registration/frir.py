"""FRIR -- Fast Range Image Registration (SPEC 4.4, dissertation Algorithms 3 and 4), batched.

Algorithm 3 (information points):
  differential image ``f_i = ||a_i - b_i|| > d_th`` (6.10) over pixels valid in both frames;
  edge weight ``w_i`` = number of ``f = 0`` pixels in the ``(2 d_r + 1)^2`` window (6.11; the
  source's ``w_min = 1``, ``w_max = 17`` are counts); edge points ``w_min < w_i < w_max`` (6.12);
  for each edge point the window of A (and of B) is searched for a depth jump larger than
  ``d_th_t`` (6.13); points with a jump in A form ``I^A``, with a jump in B ``I^B`` (6.14, 6.15).
  A point on the *back* side of the jump is moved to the nearest-depth ("front") pixel of the window.

Algorithm 4 (correspondences and transform), iterated:
  candidates ``(i, j)`` satisfy the translation bound ``| ||a_i|| - ||b_j|| | <= d_max^t`` (6.6)
  and the rotation bound ``s' = ||b_j - a_i|| - d_max^t <= chord(d_max^r) = 2 ||a_i|| sin(d_max^r/2)``
  (6.7, 6.8); weights ``w_ij = 1 / min(|C_i^A|, |C_j^B|)`` (6.9); weighted Arun SVD
  (:func:`rigid_fit`); B is moved by the result, both bounds are halved (6.21, 6.22), until the
  update is below ``eps``.

The candidate search never builds the ``|I^A| x |I^B|`` matrix: ``I^B`` (moved by the current
estimate) is splatted into an index image of A's camera, and each ``a_i`` looks only at the
``(2 r + 1)^2`` pixel window that can hold points within the current bounds (``r`` from the bound
and the focal length, capped by ``r_max``). Per frame at most ``n_max`` information points are kept
(uniform thinning in raster order).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from .rigid import RegistrationResult

__all__ = ["frir_register", "information_points"]


_RAYS: dict = {}


def _rays_norm(K: Tensor, H: int, W: int) -> tuple[Tensor, Tensor, Tensor]:
    """Pixel rays (x, y components, z = 1) and their norms, ``(B, H, W)`` each (cached per camera)."""
    key = None
    if not K.requires_grad:
        key = (K.device, K.dtype, H, W, tuple(K[:, :2].reshape(-1).tolist()))
        hit = _RAYS.get(key)
        if hit is not None:
            return hit
    out = _rays_norm_make(K, H, W)
    if key is not None:
        if len(_RAYS) > 8:
            _RAYS.clear()
        _RAYS[key] = out
    return out


def _rays_norm_make(K: Tensor, H: int, W: int) -> tuple[Tensor, Tensor, Tensor]:
    v = torch.arange(H, dtype=K.dtype, device=K.device).view(1, H, 1)
    u = torch.arange(W, dtype=K.dtype, device=K.device).view(1, 1, W)
    rx = ((u - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None]).expand(-1, H, W)
    ry = ((v - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None]).expand(-1, H, W)
    return rx.contiguous(), ry.contiguous(), torch.sqrt(rx * rx + ry * ry + 1)


def _compact(mask: Tensor, n_max: int) -> Tensor:
    """``(B, M)`` bool -> ``(B, n)`` int64 indices of True entries (uniformly thinned in raster
    order when there are more than ``n_max``), ``-1`` padded; ``n <= n_max`` is the largest count."""
    B, M = mask.shape
    nz = mask.nonzero()
    out = torch.full((B, n_max), -1, dtype=torch.int64, device=mask.device)
    if nz.shape[0] == 0:
        return out
    b, pix = nz[:, 0], nz[:, 1]
    counts = torch.bincount(b, minlength=B)
    n_max = int(min(n_max, int(counts.max())))  # pad only to the largest count of the batch
    out = out[:, :n_max]
    start = torch.cumsum(counts, 0) - counts
    rank = torch.arange(nz.shape[0], device=mask.device) - start[b]
    step = ((counts + n_max - 1) // n_max).clamp_min(1)
    keep = (rank % step[b]) == 0
    slot = rank // step[b]
    out[b[keep], slot[keep]] = pix[keep]
    return out


def _box_count(m: Tensor, r: int) -> Tensor:
    """``(B, H, W)`` bool -> ``(B, H, W)`` uint8 (int32 for ``r > 7``): number of True pixels in the ``(2r+1)^2`` window
    around each pixel (outside the image counts as False); two passes of ``2r`` shifted adds."""
    B, H, W = m.shape
    u = F.pad(m.to(torch.uint8 if (2 * r + 1) ** 2 < 256 else torch.int32), (r, r, r, r))
    h = u[:, :, 0:W].clone()
    for k in range(1, 2 * r + 1):  # 2r shifted slices (window offsets, not pixels)
        h += u[:, :, k:k + W]
    out = h[:, 0:H].clone()
    for k in range(1, 2 * r + 1):
        out += h[:, k:k + H]
    return out


def _pack(idx: Tensor, pts: Tensor) -> tuple[Tensor, Tensor]:
    """Move the filled slots (``idx >= 0``) of ``(B, n)`` / ``(B, n, 3)`` to the front (stable)
    and cut the padding to the largest count of the batch."""
    v = idx >= 0
    k = int(v.sum(1).max()) if idx.numel() else 0
    order = torch.argsort((~v).to(torch.uint8), dim=1, stable=True)[:, :k]
    return idx.gather(1, order), pts.gather(1, order[..., None].expand(-1, -1, 3))


def _window_offsets(r: int, W: int, device) -> tuple[Tensor, Tensor]:
    d = torch.arange(-r, r + 1, device=device)
    dy, dx = torch.meshgrid(d, d, indexing="ij")
    return dy.reshape(-1), dx.reshape(-1)


def _dedupe(idx: Tensor) -> Tensor:
    """``(B, n)`` indices with ``-1`` padding -> same with repeated indices per row set to ``-1``."""
    s, _ = torch.sort(idx, dim=1)
    dup = torch.zeros_like(s, dtype=torch.bool)
    dup[:, 1:] = s[:, 1:] == s[:, :-1]
    return torch.where(dup, torch.full_like(s, -1), s)


def _rigid_fit_segments(a: Tensor, b: Tensor, w: Tensor, seg: Tensor, B: int) -> Tensor:
    """:func:`rigid_fit` for a flat list of weighted pairs ``a, b (M, 3)``, ``w (M,)`` belonging to
    batch entries ``seg (M,)``: per-entry weighted centroids and cross-covariance by
    ``index_add``, then the same SVD solution."""
    dt, dev = a.dtype, a.device
    sw = torch.zeros(B, dtype=dt, device=dev).index_add(0, seg, w)
    ok = sw > 0
    swc = torch.where(ok, sw, torch.ones_like(sw))
    ab = torch.zeros(B, 3, dtype=dt, device=dev).index_add(0, seg, w[:, None] * a) / swc[:, None]
    bb = torch.zeros(B, 3, dtype=dt, device=dev).index_add(0, seg, w[:, None] * b) / swc[:, None]
    ac = a - ab[seg]
    bc = b - bb[seg]
    Hm = torch.zeros(B, 9, dtype=dt, device=dev).index_add(0, seg, ((w[:, None] * bc)[:, :, None] * ac[:, None, :]).reshape(-1, 9))
    Hm = Hm.reshape(B, 3, 3) / swc[:, None, None]
    U, S, Vh = torch.linalg.svd(Hm)
    V = Vh.transpose(1, 2)
    d = torch.sign(torch.linalg.det(V @ U.transpose(1, 2)).detach())
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.cat([torch.ones(B, 2, dtype=dt, device=dev), d[:, None]], 1)
    R = V @ (D[..., None] * U.transpose(1, 2))
    t = ab - (R @ bb[..., None])[..., 0]
    eye = torch.eye(3, dtype=dt, device=dev).expand(B, 3, 3)
    R = torch.where(ok[:, None, None], R, eye)
    t = torch.where(ok[:, None], t, torch.zeros_like(t))
    T = torch.cat([torch.cat([R, t[..., None]], 2), torch.tensor([0, 0, 0, 1], dtype=dt, device=dev).expand(B, 1, 4)], 1)
    return T


def information_points(
    depth_a: Tensor,
    depth_b: Tensor,
    K: Tensor,
    *,
    d_th: float = 0.02,
    d_r: int = 2,
    w_min: float = 1,
    w_max: float = 17,
    d_th_t: float = 0.05,
    n_max: int = 2048,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Algorithm 3: information points of A and B.

    Args:
        depth_a, depth_b: ``(B, 1, H, W)`` metres (0 = invalid); K: ``(B, 3, 3)``.
        d_th: differential-image threshold on ``||a_i - b_i||`` (metres, 6.10).
        d_r: window radius in pixels for the edge weight and the front-edge search.
        w_min, w_max: edge-weight bounds (counts of ``f = 0`` pixels in the window, 6.12).
        d_th_t: depth jump that makes a window contain an edge (metres, 6.13).
        n_max: most information points kept per frame and image.

    Returns:
        ``idx_a (B, n)``, ``idx_b (B, n)`` (``n <= n_max``) int64 flat pixel indices of ``I^A`` / ``I^B``
        (after the back-to-front correction, duplicates removed, ``-1`` = empty slot), and the
        unprojected points ``pts_a (B, n, 3)``, ``pts_b (B, n, 3)`` (0 in empty slots).
    """
    B, _, H, W = depth_a.shape
    za, zb = depth_a[:, 0], depth_b[:, 0]
    rx, ry, rn = _rays_norm(K, H, W)
    # (6.10): ||a_i - b_i|| = |z_a - z_b| * ||ray_i|| for points on one pixel ray
    with torch.no_grad():  # masks only (the points keep the graph, below)
        both = torch.minimum(za, zb) > 0  # valid in both frames (one comparison pass)
        f = both & ((za - zb).abs_().mul_(rn) > d_th)
        # (6.11) as a count of f = 0 pixels (valid in both frames) in the (2 d_r + 1)^2 window:
        # separable uint8 box sum (exact integer counts; ~40x faster than avg_pool2d on one thread)
        w = _box_count(both & ~f, d_r)
        # (6.12) on integer counts: w_min < w < w_max <=> lo1 <= w <= hi1
        kk = (2 * d_r + 1) ** 2
        lo1, hi1 = max(math.floor(w_min) + 1, 0), min(math.ceil(w_max) - 1, kk)
        if lo1 > hi1:
            E = torch.zeros_like(f)
        elif lo1 == 0 and hi1 == kk:
            E = f
        elif w.dtype == torch.uint8:  # one pass: uint8 wraps below lo1 to >= 256 - lo1 > hi1 - lo1
            E = f & ((w - lo1) <= hi1 - lo1)
        else:
            E = f & (w >= lo1) & (w <= hi1)
    e = _compact(E.reshape(B, -1), n_max)  # (B, n)
    ve = e >= 0
    ec = e.clamp_min(0)
    n = e.shape[1]
    # window pixels as flat indices (clamped; pixels outside the image are masked to depth 0 =
    # invalid with a separable in-bounds test: no padded copy of the full images)
    dy, dx = _window_offsets(d_r, W, depth_a.device)
    off_u = dy * W + dx  # (kk,) flat offsets of the window
    dd = torch.arange(-d_r, d_r + 1, device=depth_a.device)
    ue, vq = (ec % W)[..., None] + dd, (ec // W)[..., None] + dd  # (B, n, k) window columns / rows
    inb = (((vq >= 0) & (vq < H))[..., :, None] & ((ue >= 0) & (ue < W))[..., None, :]).reshape(B, n, kk)
    nbf = (ec[..., None] + off_u).clamp_(0, H * W - 1).reshape(B, -1)  # (B, n*kk)

    # both frames at once (a leading side axis of 2): the window tests of (6.13) for A and B
    zfs = (za.reshape(B, -1), zb.reshape(B, -1))
    with torch.no_grad():
        zn = torch.stack([zf.detach().gather(1, nbf) for zf in zfs]).reshape(2, B, n, kk).masked_fill_(~inb, 0.0)
        zc = torch.stack([zf.detach().gather(1, ec) for zf in zfs])  # (2, B, n)
        zmin, amin = torch.where(zn > 0, zn, torch.full_like(zn, float("inf"))).min(-1)
        zmax = zn.amax(-1).clamp_min_(0)  # largest valid depth of the window (0 if none)
        front = (zmax - zc > d_th_t) & (zc > 0)  # e lies on the near side of a jump
        back = (zc - zmin > d_th_t) | ((zc <= 0) & torch.isfinite(zmin))  # e behind a jump (or a hole)
        has = ve & (front | back)
        moved = ec + off_u[amin]  # the nearest (front) pixel of the window
        idx = torch.where(back & ~front, moved, ec)
        idx = torch.where(has, idx, torch.full_like(idx, -1))
        idx = _dedupe(idx.reshape(2 * B, n)).reshape(2, B, n)
        ic = idx.clamp_min(0)
    out = []
    for sd in range(2):
        zz = zfs[sd].gather(1, ic[sd])  # keeps the graph to the depth
        good = (idx[sd] >= 0) & (zz.detach() > 0)
        zz = torch.where(good, zz, torch.zeros_like(zz))
        pts = torch.stack([zz * rx.reshape(B, -1).gather(1, ic[sd]), zz * ry.reshape(B, -1).gather(1, ic[sd]), zz], -1)
        out.append((torch.where(good, idx[sd], torch.full_like(idx[sd], -1)), pts))
    (ia, pa), (ib, pb) = out
    return ia, ib, pa, pb


def frir_register(
    depth_a: Tensor,
    depth_b: Tensor,
    K: Tensor,
    init: Tensor | None = None,
    *,
    v_max_t: float = 0.1,
    v_max_r: float = 0.1,
    frame_dt: float = 1 / 30,
    d_th: float = 0.02,
    d_r: int = 2,
    w_min: float = 1,
    w_max: float = 17,
    d_th_t: float = 0.05,
    n_max: int = 2048,
    r_max: int = 6,
    eps: float = 1e-5,
    max_iter: int = 20,
    min_info: int = 20,
    min_corr: int = 10,
) -> RegistrationResult:
    """FRIR (Algorithms 3 and 4), batched over ``B`` pairs.

    Args:
        depth_a: ``(B, 1, H, W)`` previous frame (metres, 0 = invalid); depth_b: current frame.
        K: ``(B, 3, 3)`` intrinsics.
        init: optional ``(B, 4, 4)`` initial ``T_ab`` (e.g. from a pose guess).
        v_max_t: maximal camera speed (m/s); ``d_max^t = v_max_t * frame_dt`` (source: 0.1 m/s).
        v_max_r: maximal angular speed (rad/s); ``d_max^r = v_max_r * frame_dt`` (source: 0.1 rad/s).
        frame_dt: time between the frames (s; 30 Hz sensor).
        d_th, d_r, w_min, w_max, d_th_t, n_max: see :func:`information_points`.
        r_max: cap of the candidate-search pixel radius.
        eps: convergence on the update (rotation angle in rad + translation in m).
        max_iter: most iterations.
        min_info: fewer information points in A or B (or fewer correspondences) -> ``degenerate``,
            result = ``init`` (identity): standstill and featureless scenes.
        min_corr: fewer candidate pairs than this end the iteration (and, before any accepted
            step, make the pair ``degenerate``). Updates larger than the current bounds are rejected.

    Returns:
        :class:`RegistrationResult` (``n_info = |I^A| + |I^B|``, ``rmse`` point-to-point of the
        last candidate set, weighted).
    """
    B, _, H, W = depth_a.shape
    dt, dev = depth_a.dtype, depth_a.device
    eye = torch.eye(4, dtype=dt, device=dev).expand(B, 4, 4)
    T0 = eye.clone() if init is None else init.to(dt)
    ia, ib, pa, pb = information_points(depth_a, depth_b, K, d_th=d_th, d_r=d_r, w_min=w_min, w_max=w_max,
                                        d_th_t=d_th_t, n_max=n_max)
    # keep only the filled slots (stable, so the splat's tie-break and the sums see the same order)
    ia, pa = _pack(ia, pa)
    ib, pb = _pack(ib, pb)
    va, vb = ia >= 0, ib >= 0
    na, nbn = va.sum(1), vb.sum(1)
    n, m = pa.shape[1], pb.shape[1]
    ra = pa.norm(dim=-1)  # ||a_i||
    ra_max = float(ra.max()) if n else 0.0
    fx, fy = K[:, 0, 0, None], K[:, 1, 1, None]
    cx, cy = K[:, 0, 2, None], K[:, 1, 2, None]
    # index image of the moved I^B in A's camera, padded by r_max on every side (the padding
    # stays -1, so windows need no bounds tests); last slot: dump for points outside the image
    R = max(0, int(r_max))
    Hp, Wp = H + 2 * R, W + 2 * R
    grid = torch.full((B, Hp * Wp + 1), -1, dtype=torch.int32, device=dev)
    zlo = torch.where(va, pa[..., 2], torch.full_like(ra, float("inf"))).amin(1).clamp_min(0.3) if n else \
        torch.full((B,), 0.3, dtype=dt, device=dev)
    f_max = float(torch.maximum(fx, fy).max())
    dmt, dmr = v_max_t * frame_dt, v_max_r * frame_dt
    T = T0
    iters = torch.zeros(B, dtype=torch.int64, device=dev)
    converged = torch.zeros(B, dtype=torch.bool, device=dev)
    n_corr = torch.zeros(B, dtype=torch.int64, device=dev)
    rmse = torch.zeros(B, dtype=dt, device=dev)
    active = (na >= min_info) & (nbn >= min_info)
    iac = ia.clamp_min(0)
    base = (iac // W + R) * Wp + (iac % W + R)  # (B, n) padded-grid cell of a_i (its own pixel)
    jj = torch.arange(m, device=dev, dtype=torch.int32).expand(B, m)
    dump = torch.full_like(jj, -1)
    for it in range(max_iter):
        if not bool((active & ~converged).any()):
            break
        bq = (pb @ T[:, :3, :3].transpose(1, 2)) + T[:, None, :3, 3]  # B moved by the estimate
        z = bq[..., 2]
        ok_b = vb & (z > 1e-6)
        zs = torch.where(ok_b, z, torch.ones_like(z))
        u = torch.round(fx * bq[..., 0] / zs + cx)
        v = torch.round(fy * bq[..., 1] / zs + cy)
        ok_b = ok_b & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        cell = torch.where(ok_b, (v + R) * Wp + (u + R), torch.full_like(u, Hp * Wp)).long()
        grid.scatter_reduce_(1, cell, torch.where(ok_b, jj, dump), reduce="amax")
        # pixel radius that can hold points within the current bounds (6.6)-(6.8)
        rho = dmt + 2 * ra_max * math.sin(dmr / 2)
        r = int(min(R, max(1, math.ceil(f_max * rho / float(zlo.min())))))
        wy, wx = _window_offsets(r, W, dev)
        nw = wx.numel()
        jw = grid.gather(1, (base[..., None] + (wy * Wp + wx)).reshape(B, -1))  # (B, n * window): j or -1
        grid.scatter_(1, cell, -1)  # reset the touched cells
        # compact list of (batch, i, j) hits -- the window is mostly empty
        hb, hs = (jw >= 0).nonzero(as_tuple=True)
        hi = hs // nw
        keep = va[hb, hi]
        hb, hi, hs = hb[keep], hi[keep], hs[keep]
        hj = jw[hb, hs].long()
        A_ = pa[hb, hi]
        Bj = bq[hb, hj]
        ra_i = ra[hb, hi]
        dist = (Bj - A_).norm(dim=-1)
        chord = 2 * ra_i * math.sin(dmr / 2)
        cand = ((ra_i - Bj.norm(dim=-1)).abs() <= dmt) & (dist - dmt <= chord)  # (6.6), (6.7)-(6.8)
        hb, hi, hj, A_, Bj, dist = hb[cand], hi[cand], hj[cand], A_[cand], Bj[cand], dist[cand]
        gi, gj = hb * n + hi, hb * m + hj
        cA = torch.bincount(gi, minlength=B * n)  # |C_i^A|
        cB = torch.bincount(gj, minlength=B * m)  # |C_j^B|
        wij = 1.0 / torch.minimum(cA[gi], cB[gj]).clamp_min(1).to(dt)  # (6.9)
        ncand = torch.bincount(hb, minlength=B)
        dT = _rigid_fit_segments(A_, Bj, wij, hb, B)
        rot = torch.arccos(((dT[:, 0, 0] + dT[:, 1, 1] + dT[:, 2, 2] - 1) / 2).clamp(-1, 1))
        tn = dT[:, :3, 3].norm(dim=-1)
        upd = rot + tn
        # an update larger than the motion bounds allow is not a solution (too few / collinear
        # candidates): stop there
        plaus = (rot.detach() <= 2 * dmr + 1e-9) & (tn.detach() <= 2 * (dmt + ra_max * dmr) + 1e-9)
        step_ok = active & ~converged & (ncand >= min_corr) & plaus
        dT = torch.where(step_ok[:, None, None], dT, torch.eye(4, dtype=dt, device=dev).expand(B, 4, 4))
        T = dT @ T
        iters = iters + step_ok.long()
        ws = torch.zeros(B, dtype=dt, device=dev).index_add_(0, hb, wij).clamp_min(1e-30)
        res = torch.zeros(B, dtype=dt, device=dev).index_add_(0, hb, wij * dist * dist) / ws
        rmse = torch.where(step_ok, res.clamp_min(0).sqrt(), rmse)
        n_corr = torch.where(step_ok, ncand, n_corr)
        converged = converged | (step_ok & (upd.detach() < eps)) | (active & ~step_ok)
        dmt, dmr = dmt / 2, dmr / 2  # (6.21), (6.22)
    degenerate = ~active | (n_corr < min_corr)
    T = torch.where(degenerate[:, None, None], T0, T)
    converged = converged & ~degenerate
    return RegistrationResult(T_ab=T, n_info=na + nbn, n_corr=n_corr, iterations=iters, converged=converged,
                              degenerate=degenerate, rmse=rmse)
