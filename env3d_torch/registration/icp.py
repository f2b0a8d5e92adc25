"""Projective-association point-to-plane ICP (KinectFusion style), batched over frame pairs.

Coarse-to-fine over a depth pyramid: the finest level (160x120 for 640x480 input) is a
validity-aware 4x4 block mean of the input (averages the structured-light noise), coarser levels
are validity-aware 2x2 means (blocks that straddle a depth jump are dropped). Each level: target vertex and normal maps (normals from
central-difference cross products), source points transformed by the current estimate and
projected into the target image (projective data association), distance and normal
compatibility gates, Huber weights, and a batched 6x6 Gauss-Newton solve with
``torch.linalg.solve`` for all ``B`` pairs at once. Everything is vectorised torch; the
graph to the input depth is kept (gather indices are piecewise constant).
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from .rigid import RegistrationResult, se3_exp

__all__ = ["icp_register", "depth_pyramid", "vertex_normal_maps"]


def _down2(depth: Tensor, jump_th: float) -> Tensor:
    """Validity-aware 2x2 mean of ``(B,1,H,W)`` depth (0 = invalid). A block whose mean differs
    from its valid maximum by more than ``jump_th * mean`` (it straddles a depth jump) is
    invalid."""
    s = F.avg_pool2d(depth, 2)
    c = F.avg_pool2d((depth > 0).to(depth.dtype), 2)
    mean = s / c.clamp_min(0.25)
    mx = F.max_pool2d(depth, 2)
    return torch.where(mx - mean <= jump_th * mean, mean, torch.zeros_like(mean))


def _block_mean(depth: Tensor, k: int, jump_th: float) -> Tensor:
    """Validity-aware ``k x k`` block mean of ``(B,1,H,W)`` depth (0 = invalid): block sums of
    depth, validity and depth^2, accumulated over the ``k`` strided row slices (one read of the
    image, no full-resolution temporaries; ~0.7 ms per 640x480 frame on one CPU thread). A block
    whose depth standard deviation exceeds ``jump_th / 2`` times its mean (a block split evenly
    across a depth step of ``jump_th * mean`` has exactly that spread) takes the depth of its pixel
    ``(1, 1)`` instead (a real measurement, no phantom point between two surfaces)."""
    if k == 1:
        return depth
    n = float(k * k)
    h, w = depth.shape[-2] // k, depth.shape[-1] // k
    rows = [depth[..., i:h * k:k, : w * k] for i in range(k)]  # k strided views (B,1,h,w*k)
    rs = rows[0] + rows[1]
    with torch.no_grad():
        r0 = rows[0].detach()
        rq = r0 * r0
        for i in range(1, k):
            ri = rows[i].detach()
            rq.addcmul_(ri, ri)
        # valid: depth > 0 (depth is never < 0); one contiguous bool pass, uint8 row sums
        u = depth.detach().bool().view(torch.uint8)[..., : h * k, : w * k]
        rc = u[..., 0::k, :] + u[..., 1::k, :]
        for i in range(2, k):
            rc += u[..., i::k, :]
    for i in range(2, k):
        rs += rows[i]
    s = _block_sum_cols(rs, k) / n
    with torch.no_grad():
        c = _block_sum_cols(rc, k).to(depth.dtype) / n  # share of valid pixels
        q = _block_sum_cols(rq, k) / n
    cc = c.clamp_min(1.0 / n)
    mean = s / cc
    md = mean.detach()
    var = q / cc - md * md
    ok = (c > 0) & (var <= (0.5 * jump_th) ** 2 * md * md)
    # a block across a depth step (or a steep slope at low resolution) keeps one real sample
    # (pixel (1, 1) of the block, 0.5 px from its centre) instead of a phantom mean
    return torch.where(ok, mean, depth[:, :, 1::k, 1::k][..., :mean.shape[-2], :mean.shape[-1]])


def _block_sum_cols(r: Tensor, k: int) -> Tensor:
    """Sum of each run of ``k`` columns of ``(..., w*k)`` (the column pass of a block sum)."""
    c = r[..., 0::k] + r[..., 1::k]
    for j in range(2, k):
        c += r[..., j::k]
    return c


def _same_bits(a: Tensor, b: Tensor) -> bool:
    """``a`` and ``b`` hold bit-identical values (same shape and dtype): compared as int64 words
    where the layout allows (~4x faster than ``torch.equal`` on float32 on one CPU thread; bitwise
    identity is exactly what sharing a pyramid level needs)."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.dtype in (torch.float32, torch.float64) and a.shape[-1] * a.element_size() % 8 == 0:
        try:
            return torch.equal(a.view(torch.int64), b.view(torch.int64))
        except RuntimeError:  # layout does not allow the view
            pass
    return torch.equal(a, b)


PYRAMID_FIRST = ("subsample", "mean", "block", "sub_mean")


def depth_pyramid(depth: Tensor, K: Tensor, n_levels: int, finest: int = 1, jump_th: float = 0.05,
                  first: str = "subsample") -> list[tuple[Tensor, Tensor]]:
    """Depth pyramid, finest first.

    Args:
        depth: ``(B, 1, H, W)`` metres, 0 = invalid.
        K: ``(B, 3, 3)`` intrinsics of ``depth``.
        n_levels: number of levels returned.
        finest: the finest returned level is downsampled by ``s = 2**finest``.
        jump_th: relative depth spread (unitless) above which a block is invalid.
        first: how the finest level is made: ``"subsample"`` (every ``s``-th pixel, one cheap
            strided copy; nothing else touches the full-resolution image; the noise of single
            pixels is kept), ``"mean"`` (repeated validity-aware 2x2 means: the noise averaged over
            ``s x s`` pixels, slowest), ``"block"`` (one validity-aware ``s x s`` block mean, see
            :func:`_block_mean`; noise averaged like ``"mean"`` at ~1/3 of its cost) or
            ``"sub_mean"`` (every ``s/2``-th pixel, then one validity-aware 2x2 mean: 4 samples
            per block, reads 1/4 of the image).
            Coarser levels always use the 2x2 mean.

    Returns:
        list of ``(depth_l (B,1,H/2^l,W/2^l), K_l (B,3,3))`` for ``l = finest .. finest+n_levels-1``.
    """
    if first not in PYRAMID_FIRST:
        raise ValueError(f"first must be one of {PYRAMID_FIRST}, got {first!r}")
    out = []
    f = 1.0  # level pixel (x_l, y_l) maps to full-resolution pixel (f * x_l + off, f * y_l + off_y)
    off = off_y = 0.0
    d = depth
    start = 0
    if finest > 0 and first != "mean":
        s = 2 ** finest
        if first == "subsample":
            d = depth[:, :, ::s, ::s].contiguous()
            f = float(s)
        elif first == "block":
            d = _block_mean(depth, s, jump_th)
            f, off, off_y = float(s), 0.5 * (s - 1), 0.5 * (s - 1)
        else:  # sub_mean
            h = s // 2
            d = _down2(depth[:, :, ::h, ::h] if h > 1 else depth, jump_th)
            f, off, off_y = float(s), 0.5 * h, 0.5 * h
        start = finest
    for lvl in range(start, finest + n_levels):
        if lvl > start:
            d = _down2(d, jump_th)
            off = off + 0.5 * f  # centre of a 2x2 block: old pixel 2i + 0.5
            off_y = off_y + 0.5 * f
            f = f * 2
        if lvl >= finest:
            Kl = K.clone()
            Kl[:, 0, 0] = K[:, 0, 0] / f
            Kl[:, 1, 1] = K[:, 1, 1] / f
            Kl[:, 0, 2] = (K[:, 0, 2] - off) / f
            Kl[:, 1, 2] = (K[:, 1, 2] - off_y) / f
            out.append((d, Kl))
    return out


def _finest_level(depth: Tensor, K: Tensor, finest: int, mode: str, jump_th: float) -> tuple[Tensor, Tensor]:
    """The finest pyramid level (downsampled by ``2**finest``) and its intrinsics."""
    lv = depth_pyramid(depth, K, 1, finest, jump_th, mode)
    return lv[0]


def _ray_xy(K: Tensor, h: int, w: int) -> tuple[Tensor, Tensor]:
    v = torch.arange(h, dtype=K.dtype, device=K.device).view(1, h, 1)
    u = torch.arange(w, dtype=K.dtype, device=K.device).view(1, 1, w)
    rx = (u - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None]
    ry = (v - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None]
    return rx, ry


def vertex_normal_maps(depth: Tensor, K: Tensor, jump_th: float = 0.05, curv_th: float | None = None,
                       curv_pow: float = 1.0) -> tuple[Tensor, Tensor]:
    """Vertex map and central-difference normals.

    Args:
        depth: ``(B, 1, h, w)`` metres (0 = invalid); K: ``(B, 3, 3)``.
        jump_th: relative depth difference (unitless) between the two neighbours of a central
            difference above which no normal is made.
        curv_th: optional bound on the relative second difference of inverse depth
            ``|z / z_l + z / z_r - 2| < curv_th * z^(curv_pow - 1)`` (per image axis; ~
            ``|z_l + z_r - 2 z| / z``, but exactly 0 on any plane) above which no normal is made
            (creases, where a central difference mixes two faces).
        curv_pow: depth exponent of the ``curv_th`` bound (1: relative to depth; 2: follows the
            structured-light noise ``sigma ~ z^2``, so far noisy pixels are not dropped).

    Returns:
        points ``(B, 3, h, w)`` and normals ``(B, 3, h, w)`` (unit, ``n . p < 0``; 0 where
        undefined: invalid pixel or neighbour, depth jump, image border).
    """
    B, _, h, w = depth.shape
    z = depth[:, 0]
    rx, ry = _ray_xy(K, h, w)
    X = z * rx
    Y = z * ry
    P = torch.stack([X, Y, z], 1)
    c = (slice(None), slice(1, -1), slice(1, -1))
    L = (slice(None), slice(1, -1), slice(0, -2))
    Rr = (slice(None), slice(1, -1), slice(2, None))
    U = (slice(None), slice(0, -2), slice(1, -1))
    D = (slice(None), slice(2, None), slice(1, -1))
    ax, ay, az = X[Rr] - X[L], Y[Rr] - Y[L], z[Rr] - z[L]
    bx, by, bz = X[D] - X[U], Y[D] - Y[U], z[D] - z[U]
    # n = b x a (y-difference cross x-difference) points towards the camera
    nx = by * az - bz * ay
    ny = bz * ax - bx * az
    nz = bx * ay - by * ax
    zc = z[c]
    with torch.no_grad():  # masks (no gradient flows through comparisons)
        zd = z.detach()
        vd = zd > 0
        zcd = zd[c]
        lim = (2 * jump_th) * zcd
        ok = vd[L] & vd[Rr] & vd[U] & vd[D] & vd[c] & (az.detach().abs() < lim) & (bz.detach().abs() < lim)
        if curv_th is not None and curv_th > 0:
            # second difference of inverse depth (linear in pixel coordinates on any plane, so a plane
            # passes at every slope and resolution), relative: |z/z_l + z/z_r - 2| ~ |z_l + z_r - 2z| / z
            # (where a neighbour is invalid the quotient is inf/nan and ``ok`` is already False)
            cl = curv_th * (zcd * zcd if curv_pow == 3 else zcd ** (curv_pow - 1))
            okc = ok & ((zcd / zd[L] + zcd / zd[Rr] - 2).abs_() < cl) & ((zcd / zd[U] + zcd / zd[D] - 2).abs_() < cl)
            # at low resolution most pixels are near a crease: the gate is skipped per image where
            # it would remove more than a quarter of the normals (640x480 input: ~5 % at 160x120,
            # 15-20 % at 80x60, 15-40 % at 40x30)
            keep = okc.sum((1, 2)) * 4 >= ok.sum((1, 2)) * 3
            ok = torch.where(keep[:, None, None], okc, ok)
    nn = torch.sqrt((nx * nx + ny * ny + nz * nz).clamp_min(1e-30))
    with torch.no_grad():
        ok &= nn.detach() > 1e-15
        flip = (nx * X[c] + ny * Y[c] + nz * zc).detach() > 0  # orient towards the camera
    s = torch.where(ok, 1 / nn.clamp_min(1e-30), torch.zeros_like(nn))
    s = torch.where(flip, -s, s)
    N = torch.zeros(B, 3, h, w, dtype=depth.dtype, device=depth.device)
    if torch.is_grad_enabled() and s.requires_grad:
        N[:, :, 1:-1, 1:-1] = torch.stack([nx * s, ny * s, nz * s], 1)
    else:  # written in place (no stacked temporary)
        for i, ni in enumerate((nx, ny, nz)):
            torch.mul(ni, s, out=N[:, i, 1:-1, 1:-1])
    return P, N


def _as_tuple(x, n: int, name: str) -> tuple:
    if isinstance(x, (int, float)):
        return (x,) * n
    x = tuple(x)
    if len(x) < n:
        raise ValueError(f"{name} must have one entry per pyramid level ({n}, finest first), got {len(x)}")
    return x[:n]


def icp_register(
    depth_a: Tensor,
    depth_b: Tensor,
    K: Tensor,
    init: Tensor | None = None,
    *,
    n_levels: int = 3,
    finest_level: int = 2,
    iterations: Sequence[int] = (2, 1, 4),
    d_max: Sequence[float] = (0.05, 0.1, 0.2),
    alpha_th: float = 30.0,
    huber_delta: float = 0.003,
    jump_th: float = 0.05,
    curv_th: float | None = 0.015,
    curv_pow: float = 3.0,
    z_max: float = 5.0,
    pyramid_first: str = "block",
    eps: float = 1e-5,
    damping: float = 1e-6,
    min_corr: int = 30,
    degenerate_th: float = 1e-4,
    depth_weight_pow: float = 4.0,
    huber_scaled: bool = True,
    src_stride: int = 2,
    min_level_width: int = 160,
) -> RegistrationResult:
    """Point-to-plane ICP with projective association on a depth pyramid, batched over pairs.

    Args:
        depth_a: ``(B, 1, H, W)`` target (previous) depth, metres, 0 = invalid.
        depth_b: ``(B, 1, H, W)`` source (current) depth.
        K: ``(B, 3, 3)`` intrinsics (shared by a and b of a pair).
        init: optional ``(B, 4, 4)`` initial ``T_ab``.
        n_levels: pyramid levels used (coarsest = ``finest_level + n_levels - 1``).
        finest_level: finest level is the input downsampled by ``2**finest_level``
            (2: 160x120 for 640x480); an upper bound, see ``min_level_width``.
        iterations: Gauss-Newton iterations per level, finest first.
        d_max: correspondence distance gate per level, finest first (metres; the source's ICP
            baseline uses 0.2 m).
        alpha_th: normal compatibility gate, degrees between target normal and rotated source normal.
        huber_delta: Huber scale of the point-to-plane residual (metres).
        jump_th: relative depth jump (unitless) that breaks pyramid blocks and normals.
        curv_th: crease bound ``|z / z_l + z / z_r - 2| < curv_th * z^(curv_pow - 1)`` (inverse-depth
            second difference, ~ ``|z_l + z_r - 2 z| / z``, 0 on planes at any slope; per image
            axis) above which a pixel gets no normal (creases, where a central
            difference mixes two faces and biases the point-to-plane residuals); ``None`` = off.
            See :func:`vertex_normal_maps`. Default 0.015 with ``curv_pow = 3`` (far
            Kinect pixels, whose disparity steps look like creases, are kept).
        curv_pow: depth exponent of the ``curv_th`` bound (unitless).
        z_max: depth beyond which points are ignored (metres; passthrough of the source).
        pyramid_first: how the finest level is made: ``"block"`` (default: validity-aware
            ``2**finest_level`` block means; averaging the depth noise removes the normal-noise
            bias of single-pixel subsampling, which drifts 10.9 mm over the 60-frame synthetic
            slow walk), ``"subsample"`` (cheapest, ~1.5 ms/pair less;
            ``configs/registration/icp_subsample.yaml``), ``"mean"`` or ``"sub_mean"`` (see
            :func:`depth_pyramid`).
        eps: convergence threshold on the update ``|xi|`` (rad / m); a level ends early when every
            pair of the batch is below it.
        damping: Levenberg damping added to the 6x6 normal equations (relative to their trace).
        min_corr: fewer correspondences than this -> no update (and ``degenerate``).
        degenerate_th: smallest / largest eigenvalue of the (depth-scaled) 6x6 information
            matrix below which the pair is ``degenerate`` (result = ``init``).
        depth_weight_pow: residuals are weighted by ``z^-depth_weight_pow`` (inverse variance of
            a depth noise growing like ``z^(pow/2)``; structured light: ``sigma ~ z^2`` -> 4; 0 = off).
        huber_scaled: scale ``huber_delta`` with the same noise model (``delta * z^(pow/2)``).
        src_stride: on the finest level only every ``src_stride``-th source pixel (per axis) is
            associated; the target stays dense (cost / ``src_stride^2``).
        min_level_width: the finest level is downsampled only as far as its width stays
            ``>= min_level_width`` pixels (640 wide: level 2, 160 px; 320: level 1; 128: level 0,
            full resolution), so small images are not registered on a 32x24 level; 0 = off
            (``finest_level`` as given).

    Returns:
        :class:`RegistrationResult` (``n_info``: valid source points at the finest level).
    """
    B, _, H, W = depth_a.shape
    dt, dev = depth_a.dtype, depth_a.device
    if min_level_width and min_level_width > 0:
        cap = int(math.floor(math.log2(W / min_level_width))) if W >= min_level_width else 0
        finest_level = max(0, min(finest_level, cap))
    iterations = _as_tuple(iterations, n_levels, "iterations")
    d_max = _as_tuple(d_max, n_levels, "d_max")
    if not 0 <= alpha_th < 90:
        raise ValueError(f"alpha_th must be in [0, 90) degrees, got {alpha_th}")
    eye = torch.eye(4, dtype=dt, device=dev).expand(B, 4, 4)
    T0 = eye.clone() if init is None else init.to(dt)
    T = T0
    # finest level of both batches; consecutive-pair batches (b[k] == a[k+1], as in odometry)
    # share one pyramid and one set of normal maps; with an averaging finest level, also that
    # level is made once per frame (the full-resolution equality test costs ~0.6 ms per pair)
    if B > 1 and pyramid_first != "subsample" and not depth_a.requires_grad and not depth_b.requires_grad \
            and torch.equal(K[1:], K[:-1]) and _same_bits(depth_b[:-1], depth_a[1:]):
        fb, Kf = _finest_level(depth_b, K, finest_level, pyramid_first, jump_th)
        fa = torch.cat([_finest_level(depth_a[:1], K[:1], finest_level, pyramid_first, jump_th)[0], fb[:-1]])
    else:
        fa, Kf = _finest_level(depth_a, K, finest_level, pyramid_first, jump_th)
        fb, _ = _finest_level(depth_b, K, finest_level, pyramid_first, jump_th)
    if z_max is not None and z_max > 0:  # passthrough
        fa = torch.where(fa <= z_max, fa, torch.zeros_like(fa))
        fb = torch.where(fb <= z_max, fb, torch.zeros_like(fb))
    shared = B > 1 and not depth_a.requires_grad and not depth_b.requires_grad and _same_bits(fb[:-1], fa[1:]) \
        and torch.equal(K[1:], K[:-1])
    if shared:
        pyr_u = depth_pyramid(torch.cat([fa[:1], fb]), torch.cat([Kf[:1], Kf]), n_levels, 0, jump_th, "mean")
    else:
        pyr_a = depth_pyramid(fa, Kf, n_levels, 0, jump_th, "mean")
        pyr_b = depth_pyramid(fb, Kf, n_levels, 0, jump_th, "mean")
    cos_th = math.cos(math.radians(alpha_th))
    n_iter = torch.zeros(B, dtype=torch.int64, device=dev)
    last_step = torch.full((B,), float("inf"), dtype=dt, device=dev)
    n_corr = torch.zeros(B, dtype=torch.int64, device=dev)
    rmse = torch.zeros(B, dtype=dt, device=dev)
    Hm = torch.zeros(B, 6, 6, dtype=dt, device=dev)
    n_src = torch.zeros(B, dtype=torch.int64, device=dev)
    I6 = torch.eye(6, dtype=dt, device=dev)
    last_level = min((li for li in range(n_levels) if iterations[li] > 0), default=0)
    for li in reversed(range(n_levels)):
        if iterations[li] <= 0:
            continue
        if shared:
            du, Kl = pyr_u[li]
            Pu, Nu = vertex_normal_maps(du, Kl, jump_th, curv_th, curv_pow)
            Kl = Kl[1:]
            Pa, Na, Pb, Nb = Pu[:-1], Nu[:-1], Pu[1:], Nu[1:]
        else:
            (da, Kl), (db, _) = pyr_a[li], pyr_b[li]
            Pa, Na = vertex_normal_maps(da, Kl, jump_th, curv_th, curv_pow)
            Pb, Nb = vertex_normal_maps(db, Kl, jump_th, curv_th, curv_pow)
        h, w = Pa.shape[-2:]
        # target (B,6,h*w); its 1-pixel border and invalid pixels have n = 0, so points projected
        # outside (clamped onto the border) and invalid source points (n_b = 0) fail the normal gate.
        # gathered per target pixel: normal, plane offset n.q and depth (5 channels; 0 where invalid)
        tgt = torch.cat([Na, (Na * Pa).sum(1, keepdim=True), Pa[:, 2:]], 1).reshape(B, 5, -1)
        if li == 0 and src_stride > 1:  # sparser source on the finest level (target stays dense)
            Pb = Pb[:, :, ::src_stride, ::src_stride]
            Nb = Nb[:, :, ::src_stride, ::src_stride]
        Pb = Pb.reshape(B, 3, -1)
        Nb = Nb.reshape(B, 3, -1)
        if li == last_level:
            n_src = (Nb[:, 2] != 0).sum(1)
        fx, fy = Kl[:, 0, 0, None], Kl[:, 1, 1, None]
        cx, cy = Kl[:, 0, 2, None], Kl[:, 1, 2, None]
        Np = Pb.shape[-1]
        grad = torch.is_grad_enabled() and (Pb.requires_grad or tgt.requires_grad or T.requires_grad)
        J = None if grad else torch.empty(B, 6, Np, dtype=dt, device=dev)
        for it in range(iterations[li]):
            R, t = T[:, :3, :3], T[:, :3, 3:]
            p = torch.baddbmm(t, R, Pb)
            nbr = R @ Nb
            px, py, pz = p.unbind(1)
            iz = 1 / pz.clamp_min(1e-6)
            u = torch.round(torch.addcmul(cx, px * iz, fx)).clamp_(0, w - 1)
            v = torch.round(torch.addcmul(cy, py * iz, fy)).clamp_(0, h - 1)
            idx = torch.addcmul(u, v, torch.full_like(v, float(w))).long()
            g5 = tgt.gather(2, idx[:, None].expand(-1, 5, -1))
            nx, ny, nz, dq, qz = g5.unbind(1)
            n = g5[:, :3]
            r = nx * px + ny * py + nz * pz - dq  # n . (p - q)
            # projective association: p and q lie on one pixel ray, |p - q| ~ depth difference
            m = ((pz - qz).abs() < d_max[li]) & (nx * nbr[:, 0] + ny * nbr[:, 1] + nz * nbr[:, 2] > cos_th)
            ar = r.abs()
            if depth_weight_pow:
                zq = qz.clamp_min(0.3)
                sig = zq * zq if depth_weight_pow == 4 else zq ** (depth_weight_pow / 2)  # noise scale vs 1 m
                if huber_scaled:  # w = (delta/max(|r|,delta)) / sig^2 with delta = huber_delta * sig
                    wgt = huber_delta / (sig * torch.maximum(ar, huber_delta * sig))
                else:
                    wgt = huber_delta / (sig * sig * ar.clamp_min(huber_delta))
            else:
                wgt = huber_delta / ar.clamp_min(huber_delta)
            wgt = torch.where(m, wgt, torch.zeros_like(wgt))
            if grad:  # autograd path
                J = torch.stack([py * nz - pz * ny, pz * nx - px * nz, px * ny - py * nx, nx, ny, nz], 1)
            else:  # in-place into a preallocated buffer (fewer passes over memory)
                torch.mul(py, nz, out=J[:, 0]).addcmul_(pz, ny, value=-1)
                torch.mul(pz, nx, out=J[:, 1]).addcmul_(px, nz, value=-1)
                torch.mul(px, ny, out=J[:, 2]).addcmul_(py, nx, value=-1)
                J[:, 3:] = n
            Jw = J * wgt[:, None]
            Hm = Jw @ J.transpose(1, 2)
            g = Jw @ r[..., None]
            cnt = m.sum(1)
            tr = Hm.diagonal(dim1=1, dim2=2).sum(-1).clamp_min(1e-12)
            xi = -torch.linalg.solve(Hm + (damping * tr)[:, None, None] * I6, g)[..., 0]
            good = cnt >= min_corr
            xi = torch.where(good[:, None], xi, torch.zeros_like(xi))
            T = se3_exp(xi) @ T
            last_step = xi.detach().norm(dim=1)
            n_iter = n_iter + 1
            n_corr = cnt
            done = bool((last_step < eps).all())
            if li == last_level and (it == iterations[li] - 1 or done):
                rmse = torch.sqrt(((r * r * m).sum(1) / cnt.clamp_min(1)).clamp_min(1e-30)) * (cnt > 0)
            if done:  # every pair of the batch converged on this level
                break
    # degeneracy from the finest level's information matrix (rotation block scaled by depth)
    with torch.no_grad():
        zbar = (fa.sum((1, 2, 3)) / (fa > 0).sum((1, 2, 3)).clamp_min(1)).clamp_min(0.1)
        S = torch.ones(B, 6, dtype=dt, device=dev)
        S[:, :3] = 1 / zbar[:, None]
        Hs = Hm.detach() * S[:, :, None] * S[:, None, :]
        ev = torch.linalg.eigvalsh(Hs)
        ratio = ev[:, 0] / ev[:, -1].clamp_min(1e-30)
        degenerate = (n_corr < min_corr) | (ratio < degenerate_th) | ~torch.isfinite(T).all(-1).all(-1)
    T = torch.where(degenerate[:, None, None], T0, T)
    converged = (last_step < eps) & ~degenerate
    return RegistrationResult(T_ab=T, n_info=n_src, n_corr=n_corr, iterations=n_iter, converged=converged, degenerate=degenerate, rmse=rmse)
