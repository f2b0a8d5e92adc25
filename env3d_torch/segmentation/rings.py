"""Compiled rings of the boundary reclamation (:func:`.grg._reclaim`), CPU.

The reclamation is label propagation in rings: every front pixel scores its own plane and the planes
of its depth-continuous 4-neighbours, all pixels of a ring decide on the labels the ring started with
(a Jacobi step), then the next front is the changed pixels' neighbours. :func:`.grg._rings_np` does
each ring with NumPy array operations, ~60 array passes per ring (gathers from the image-sized
arrays among them); with the plane refits the reclamation runs 3 rounds of up to 8 rings (the
stage took 38-49 ms on the kitchen preset, 17-18 ms compiled: ``scripts/cpu_time_segmentation.py
--stages``, docs/results_segmentation_speed.md round 6). :func:`rings_numba` is the same computation as one compiled loop
(numba, ``nopython``): the same operations in the same order and dtype, so the same labels (tested
against :func:`.grg._rings_np`). It is used when numba imports; otherwise the NumPy rings run.

The other kernels here are the same kind of one-pass replacements of array code on the CPU (the
fill, the free-component mask, moment sums, pixel borders, carving masks, quadric normal equations,
colour histograms); each is tested equal to the code it replaces. The kernels are compiled on first
use and cached next to this file (numba ``cache=True``): the first ``segment()`` call after an
install compiles them once (``scripts/time_numba_compile.py``), later processes load the cache.
The cache key is the hash of all kernel files (:data:`KERNEL_FILES`, :mod:`._numba_cache`): a kernel compiles
again when a helper it calls from another file changes.
``ENV3D_NUMBA=0`` switches them off.
"""
from __future__ import annotations

import numpy as np

import os

#: the files of this folder that define compiled functions (:func:`jit_all`); their numba cache is
#: keyed by all of them together (:mod:`._numba_cache`)
KERNEL_FILES = ("rings.py", "fits_jit.py", "layers.py", "describe.py", "connectivity.py")
_njit = None
numba = None
if os.environ.get("ENV3D_NUMBA", "1") != "0":  # ENV3D_NUMBA=0: the array code everywhere
    try:  # numba is a dependency; without it (a broken install) the array code is used
        import numba

        from ._numba_cache import install as _install_cache_keys

        _install_cache_keys(os.path.dirname(os.path.abspath(__file__)), KERNEL_FILES)  # one cache key for all of them
        _njit = numba.njit(cache=True, nogil=True)
        _njit_inline = numba.njit(cache=True, nogil=True, inline="always")
    except Exception:  # pragma: no cover - only without a working numba
        numba = None
        _njit = None

__all__ = ["rings_numba", "front_numba", "fill_numba", "plane_outliers", "available"]


def available() -> bool:
    """Whether the compiled rings can run (numba imported)."""
    return _njit is not None


def _score(mn, md, ms, lab, px, py, pz, s0k, inv_rk, c02):
    """``|n.p + d| / max(s0 max(|n.p| / |p|, 0.2), ms)`` of point ``p`` to plane ``lab`` (the
    dtype of the inputs throughout)."""
    dot = mn[lab, 0] * px + mn[lab, 1] * py + mn[lab, 2] * pz
    r = abs(dot + md[lab])
    ci = abs(dot) * inv_rk
    if ci < c02:
        ci = c02
    den = s0k * ci
    if den < ms[lab]:
        den = ms[lab]
    return r / den


def _next_front(px, new, n, L, V, W, free_only):
    """The next ring's front (ascending, distinct): the valid 4-neighbours (indices clipped to the
    image, as the array code) of the ``n`` pixels ``px`` (ascending) just given the labels ``new``,
    that are free (``free_only``) or else hold another label than the one just given. Each
    neighbour offset gives an ascending list; the four are merged (no sort, no image-sized scan)."""
    N = L.size
    lists = np.empty((4, n), np.int64)
    cnts = np.zeros(4, np.int64)
    for k in range(4):
        off = 1 if k == 0 else (-1 if k == 1 else (W if k == 2 else -W))
        m = 0
        for j in range(n):
            q = px[j] + off
            if q < 0:
                q = 0
            elif q > N - 1:
                q = N - 1
            if V[q] and (L[q] < 0 if free_only else L[q] != new[j]):
                lists[k, m] = q
                m += 1
        cnts[k] = m
    out = np.empty(cnts.sum(), np.int64)
    pos = np.zeros(4, np.int64)
    o = 0
    last = -1
    while True:
        best = -1
        bv = 0
        for k in range(4):
            if pos[k] < cnts[k]:
                v = lists[k, pos[k]]
                if best < 0 or v < bv:
                    best = k
                    bv = v
        if best < 0:
            break
        pos[best] += 1
        if bv != last:  # the merged sequence is non-decreasing: repeats are adjacent
            out[o] = bv
            o += 1
            last = bv
    return out[:o]


def _rings_kernel(L, cand, P, V, sg, jp, fixed, tk, mn, md, ms, consts, iters, H, W, R, probe):
    """One call of the rings; ``L (N,)`` int64 is updated in place. ``consts`` = ``[k_px, 0.2,
    1e-24, 1.0, 1e-12]`` in the points' dtype. Returns ``(n_changed, pixels, old, new)`` of all rings
    (the rings' changes in order)."""
    N = H * W
    kp, c02, c24, one, c12 = consts[0], consts[1], consts[2], consts[3], consts[4]
    inf = np.inf
    dr4 = np.array([0, 0, 1, -1])
    dc4 = np.array([1, -1, 0, 0])
    log_px = np.empty(0, np.int64)
    log_old = np.empty(0, np.int64)
    log_new = np.empty(0, np.int64)
    n_ch = 0
    for _ in range(iters):
        K = cand.size
        keep = np.empty(K, np.int64)
        nk = 0
        for i in range(K):
            o = L[cand[i]]
            if o < 0 or not fixed[o]:
                keep[nk] = cand[i]
                nk += 1
        if nk == 0:
            break
        cand = keep[:nk]
        K = nk
        newl = np.empty(K, np.int64)
        own_a = np.empty(K, np.int64)
        for i in range(K):
            c = cand[i]
            own = L[c]
            own_a[i] = own
            px, py, pz = P[0, c], P[1, c], P[2, c]
            rsq = px * px + py * py + pz * pz
            if rsq < c24:
                rsq = c24
            inv_r = one / np.sqrt(rsq)
            s0 = kp * sg[c]
            j0 = jp[c]
            best = inf
            if own >= 0 and tk[own]:
                best = _score(mn, md, ms, own, px, py, pz, s0, inv_r, c02)
            rr = c // W
            cc = c - rr * W
            bs = inf
            bj = 0
            bl = -1
            for k in range(4):
                if k == 0:
                    inb = cc < W - 1
                    nb = c + 1
                elif k == 1:
                    inb = cc > 0
                    nb = c - 1
                elif k == 2:
                    inb = rr < H - 1
                    nb = c + W
                else:
                    inb = rr > 0
                    nb = c - W
                if nb < 0:
                    nb = 0
                elif nb > N - 1:
                    nb = N - 1
                ln = L[nb]
                if not inb or ln == own or ln < 0:
                    continue
                if not (abs(P[2, nb] - pz) <= j0) or not tk[ln]:
                    continue
                s = _score(mn, md, ms, ln, px, py, pz, s0, inv_r, c02)
                if s < bs:  # the first of equal minima (argmin)
                    bs = s
                    bj = k
                    bl = ln
            better = (bs <= 1.0) and (bs < best)
            if probe > 0 and bs <= 1.0 and best <= 1.0:
                # both planes fit: the side of the crease decides (grg._crease_side)
                a_ = own
                b_ = bl
                dr, dc = dr4[bj], dc4[bj]
                ra, ca = rr - probe * dr, cc - probe * dc
                rb, cb = rr + (probe + 1) * dr, cc + (probe + 1) * dc
                ia = ra * W + ca
                ib = rb * W + cb
                if ia < 0:
                    ia = 0
                elif ia > N - 1:
                    ia = N - 1
                if ib < 0:
                    ib = 0
                elif ib > N - 1:
                    ib = N - 1
                inside = (ra >= 0) and (ra < H) and (ca >= 0) and (ca < W) and (rb >= 0) and (rb < H) and (cb >= 0) and (cb < W)
                inside = inside and (L[ia] == a_) and (L[ib] == b_)
                na0, na1, na2 = mn[a_, 0], mn[a_, 1], mn[a_, 2]
                nb0, nb1, nb2 = mn[b_, 0], mn[b_, 1], mn[b_, 2]
                u0 = na1 * nb2 - na2 * nb1
                u1 = na2 * nb0 - na0 * nb2
                u2 = na0 * nb1 - na1 * nb0
                cs = na0 * nb0 + na1 * nb1 + na2 * nb2
                det = one - cs * cs
                ok = det > c12
                if not ok:
                    det = one
                ha, hb = -md[a_], -md[b_]
                fa = (ha - hb * cs) / det
                fb = (hb - ha * cs) / det
                x0 = fa * na0 + fb * nb0
                x1 = fa * na1 + fb * nb1
                x2 = fa * na2 + fb * nb2
                m0 = x1 * u2 - x2 * u1
                m1 = x2 * u0 - x0 * u2
                m2 = x0 * u1 - x1 * u0
                sp = m0 * px + m1 * py + m2 * pz
                sa = m0 * P[0, ia] + m1 * P[1, ia] + m2 * P[2, ia]
                sb = m0 * P[0, ib] + m1 * P[1, ib] + m2 * P[2, ib]
                if ok and (sa * sb < 0) and inside:
                    better = sp * sb > 0
            newl[i] = bl if better else own
        # apply (all decisions were taken on the ring's starting labels)
        nc = 0
        for i in range(K):
            if newl[i] != own_a[i]:
                nc += 1
        if nc == 0:
            break
        chp = np.empty(nc, np.int64)
        cho = np.empty(nc, np.int64)
        chn = np.empty(nc, np.int64)
        j = 0
        for i in range(K):
            if newl[i] != own_a[i]:
                chp[j] = cand[i]
                cho[j] = own_a[i]
                chn[j] = newl[i]
                j += 1
        for j in range(nc):
            L[chp[j]] = chn[j]
        log_px = np.concatenate((log_px, chp))
        log_old = np.concatenate((log_old, cho))
        log_new = np.concatenate((log_new, chn))
        n_ch += nc
        # next front: the changed pixels' 4-neighbours of another label
        cand = _next_front(chp, chn, nc, L, V, W, False)
    return n_ch, log_px, log_old, log_new


def _front_kernel(L, H, W, tk, mv, R, V):
    """Pixels (ascending) of every 4-neighbour pair with different labels whose own label is
    movable (``mv``) and whose neighbour's label takes (``tk``); label ``-1`` reads as ``R``."""
    N = H * W
    out = np.empty(N, np.int64)
    m = 0
    for r in range(H):
        row = r * W
        for c in range(W):  # rows and columns: no per-pixel division
            p = row + c
            lp = L[p]
            # most pixels have their label all around (sequential reads only)
            if (c == W - 1 or L[p + 1] == lp) and (c == 0 or L[p - 1] == lp) and (r == H - 1 or L[p + W] == lp) and (r == 0 or L[p - W] == lp):
                continue
            if not V[p]:
                continue
            if not mv[lp if lp >= 0 else R]:
                continue
            hit = False
            if c < W - 1:
                lq = L[p + 1]
                hit = lq != lp and tk[lq if lq >= 0 else R]
            if not hit and c > 0:
                lq = L[p - 1]
                hit = lq != lp and tk[lq if lq >= 0 else R]
            if not hit and r < H - 1:
                lq = L[p + W]
                hit = lq != lp and tk[lq if lq >= 0 else R]
            if not hit and r > 0:
                lq = L[p - W]
                hit = lq != lp and tk[lq if lq >= 0 else R]
            if hit:
                out[m] = p
                m += 1
    return out[:m]


def _fill_kernel(L, P, V, jump, sig, typ, n, d, o, r, s, kk, iters, H, W):
    """The rings of :func:`.grg._fill` (``L (N,)`` int64 in place): free valid pixels join the
    depth-continuous 4-neighbour model they fit within ``kk = k_fill k_px`` noise units (smallest
    residual; planes with the incidence cosine); the points in float64 as there."""
    N = H * W
    cand = np.empty(N, np.int64)  # the free valid pixels, ascending (one pass)
    K = 0
    for i in range(N):
        if V[i] and L[i] < 0:
            cand[K] = i
            K += 1
    cand = cand[:K]
    for _ in range(iters):
        K = cand.size
        if K == 0:
            break
        got_p = np.empty(K, np.int64)
        got_l = np.empty(K, np.int64)
        ng = 0
        for i in range(K):
            c = cand[i]
            rr = c // W
            cc = c - rr * W
            x, y, z = np.float64(P[0, c]), np.float64(P[1, c]), np.float64(P[2, c])
            pn = np.sqrt(x * x + y * y + z * z)
            if pn < 1e-12:
                pn = 1e-12
            tol0 = np.float64(sig[c])
            best_r = np.inf
            best_l = -1
            for k in range(4):
                if k == 0:
                    inb = cc > 0
                    q = c - 1
                elif k == 1:
                    inb = cc < W - 1
                    q = c + 1
                elif k == 2:
                    inb = rr > 0
                    q = c - W
                else:
                    inb = rr < H - 1
                    q = c + W
                if q < 0:
                    q = 0
                elif q > N - 1:
                    q = N - 1
                lq = L[q]
                if not inb or lq < 0 or not (abs(P[2, q] - P[2, c]) <= jump[c]):
                    continue
                nx, ny, nz = n[lq, 0], n[lq, 1], n[lq, 2]
                t = typ[lq]
                if t == 5:  # "other": no model
                    continue
                dot = nx * x + ny * y + nz * z
                if t == 1:  # cylinder: distance to the axis minus the radius
                    qx, qy, qz = x - o[lq, 0], y - o[lq, 1], z - o[lq, 2]
                    a = nx * qx + ny * qy + nz * qz
                    wx, wy, wz = qx - a * nx, qy - a * ny, qz - a * nz
                    res = abs(np.sqrt(wx * wx + wy * wy + wz * wz) - r[lq])
                    ci = 1.0
                else:
                    res = abs(dot + d[lq])
                    ci = abs(dot) / pn
                    if ci < 0.2:
                        ci = 0.2
                    if t != 0:
                        ci = 1.0
                tb = tol0 * ci
                if tb < s[lq]:
                    tb = s[lq]
                if res <= kk * tb and res < best_r:
                    best_r = res
                    best_l = lq
            if best_l >= 0:
                got_p[ng] = c
                got_l[ng] = best_l
                ng += 1
        if ng == 0:
            break
        for j in range(ng):
            L[got_p[j]] = got_l[j]
        cand = _next_front(got_p, got_l, ng, L, V, W, True)  # the free neighbours
    return L


def _add_signed(m0, m1, m2, k, x, y, z, w):
    """Adds (``w = 1.0``) or removes (``w = -1.0``) the float64 point ``(x, y, z)`` to / from the
    count, sum and upper second moments of label ``k`` (the products first, so both are exact
    counterparts)."""
    m0[k] += w
    m1[k, 0] += w * x
    m1[k, 1] += w * y
    m1[k, 2] += w * z
    m2[k, 0, 0] += w * (x * x)
    m2[k, 0, 1] += w * (x * y)
    m2[k, 0, 2] += w * (x * z)
    m2[k, 1, 1] += w * (y * y)
    m2[k, 1, 2] += w * (y * z)
    m2[k, 2, 2] += w * (z * z)


def _add_point(m0, m1, m2, k, x, y, z):
    """Adds the float64 point ``(x, y, z)`` to the count, sum and upper second moments of label ``k``."""
    _add_signed(m0, m1, m2, k, x, y, z, 1.0)


def _move_point(m0, m1, m2, k0, k1, x, y, z):
    """Moves the float64 point ``(x, y, z)`` from label ``k0`` to label ``k1`` of the moment sums
    :func:`_add_point` builds."""
    _add_signed(m0, m1, m2, k0, x, y, z, -1.0)
    _add_signed(m0, m1, m2, k1, x, y, z, 1.0)


def _symmetrize(m2):
    """Lower triangles of the ``(R,3,3)`` second moments from the upper ones, in place."""
    for k in range(m2.shape[0]):
        m2[k, 1, 0] = m2[k, 0, 1]
        m2[k, 2, 0] = m2[k, 0, 2]
        m2[k, 2, 1] = m2[k, 1, 2]


def _bin_moments_kernel(lab, P, R):
    """Per-label count, sums ``(R,3)`` and raw second moments ``(R,3,3)`` of ``P (3,N)`` float64,
    summed in the order of the points (as ``np.bincount``)."""
    m0 = np.zeros(R)
    m1 = np.zeros((R, 3))
    m2 = np.zeros((R, 3, 3))
    for i in range(lab.size):
        _add_point(m0, m1, m2, lab[i], P[0, i], P[1, i], P[2, i])
    _symmetrize(m2)
    return m0, m1, m2


def _sub_moments_kernel(L, P, sub, R):
    """:func:`_bin_moments_kernel` of the labelled pixels on every ``sub``-th row and column of
    ``L (H,W)`` / ``P (3,H,W)`` (points converted to float64), in pixel order."""
    H, W = L.shape
    m0 = np.zeros(R)
    m1 = np.zeros((R, 3))
    m2 = np.zeros((R, 3, 3))
    for r in range(0, H, sub):
        for c in range(0, W, sub):
            k = L[r, c]
            if k < 0:
                continue
            _add_point(m0, m1, m2, k, np.float64(P[0, r, c]), np.float64(P[1, r, c]), np.float64(P[2, r, c]))
    _symmetrize(m2)
    return m0, m1, m2


def _carve_sides_kernel(Ls, Ps, sg, take, n, d, k_rms, c02, c24):
    """Masks ``(2,Hs,Ws)`` uint8 of the subsampled pixels of taking segments that lie beyond
    ``k_rms`` pixel noise (with the incidence cosine) on the positive / negative side of their
    plane (:func:`.grg._carve`); ``n``, ``d`` in the points' dtype."""
    Hs, Ws = Ls.shape
    out = np.zeros((2, Hs, Ws), np.uint8)
    for r in range(Hs):
        for c in range(Ws):
            k = Ls[r, c]
            if k < 0 or not take[k]:
                continue
            px, py, pz = Ps[0, r, c], Ps[1, r, c], Ps[2, r, c]
            dot = n[k, 0] * px + n[k, 1] * py + n[k, 2] * pz
            rr = dot + d[k]
            q = px * px + py * py + pz * pz
            if q < c24:
                q = c24
            ci = abs(dot) / np.sqrt(q)
            if ci < c02:
                ci = c02
            if abs(rr) > k_rms * sg[r, c] * ci:
                if rr > 0:
                    out[0, r, c] = 1
                elif rr < 0:
                    out[1, r, c] = 1
    return out


def _plane_outliers_kernel(X, sg, zk, nuk, s_a, s_0, lo, hi, n, d, rms, k, c02, c24):
    """Mask ``(M,)`` uint8 over the points ``X (3,M)``: ``1`` where a point lies farther than
    ``k max(sigma cos, rms)`` from the plane ``n (S,3)``, ``d (S,)``, ``rms (S,)`` of its segment
    (segment ``j`` holds ``X[:, lo[j]:hi[j]]``; ``cos`` the incidence cosine, at least ``c02``). The
    noise bound ``sigma`` is ``sg (M,)`` when given (``sg.size == M``), else the noise model
    ``nu(z) (s_0 + s_a z^2)`` with ``nu`` piecewise linear through ``(zk, nuk)`` (clamped at the
    ends, as :class:`.cells.NoiseModel`); float64 arithmetic."""
    M = X.shape[1]
    out = np.zeros(M, np.uint8)
    K = zk.size
    own = sg.size == M
    kk, c2 = k * k, c02 * c02
    for j in range(lo.size):
        nx, ny, nz, dj, rj2 = n[j, 0], n[j, 1], n[j, 2], d[j], rms[j] * rms[j]
        for i in range(lo[j], hi[j]):
            px, py, pz = np.float64(X[0, i]), np.float64(X[1, i]), np.float64(X[2, i])
            dot = nx * px + ny * py + nz * pz
            rr = dot + dj
            if rr * rr <= kk * rj2:  # within k rms: never an outlier (the bound is max(sigma cos, rms))
                continue
            if own:
                s = np.float64(sg[i])
            else:
                nu = nuk[0]
                if K > 1:
                    if pz >= zk[K - 1]:
                        nu = nuk[K - 1]
                    elif pz > zk[0]:
                        b = 1
                        while zk[b] < pz:
                            b += 1
                        nu = nuk[b - 1] + (nuk[b] - nuk[b - 1]) * (pz - zk[b - 1]) / (zk[b] - zk[b - 1])
                s = nu * (s_0 + s_a * pz * pz)
            # |n.p + d| > k max(s max(|n.p| / |p|, c02), rms), squared and times |p|^2: no root, no division
            qq = px * px + py * py + pz * pz
            if qq < c24:
                qq = c24
            cq = dot * dot
            if cq < c2 * qq:
                cq = c2 * qq
            t = s * s * cq
            if t < rj2 * qq:
                t = rj2 * qq
            if rr * rr * qq > kk * t:
                out[i] = 1
    return out


def _pixel_borders_kernel(Lc, P, V, sg, c, typ, n, d, o, r, s, kpx, c02, c12):
    """:func:`.grg._pixel_borders`: pixel labels ``(Hc c, Wc c)`` from the block labels ``Lc``;
    in a border block (a 4-neighbour block of another label, some label >= 0) every valid pixel
    takes the model of the distinct block labels around it (descending: ties go to the larger)
    with the smallest residual within ``k_px max(sigma cos, rms)`` (planes; cylinders without the
    cosine; "other" never), else -1. ``P (3,Hp,Wp)``, ``n/d/o/r/s`` in the points' dtype, ``sg``
    and ``kpx`` in the noise bound's."""
    Hc, Wc = Lc.shape
    Hp, Wp = Hc * c, Wc * c
    out = np.empty((Hp, Wp), np.int64)
    cand = np.empty(5, np.int64)
    for bi in range(Hc):
        for bj in range(Wc):
            l0 = Lc[bi, bj]
            nbs = (l0,
                   Lc[bi, bj + 1] if bj + 1 < Wc else -1,
                   Lc[bi, bj - 1] if bj > 0 else -1,
                   Lc[bi + 1, bj] if bi + 1 < Hc else -1,
                   Lc[bi - 1, bj] if bi > 0 else -1)
            border = False
            anyp = False
            for v in nbs:
                if v != l0:
                    border = True
                if v >= 0:
                    anyp = True
            if not (border and anyp):
                for u in range(bi * c, bi * c + c):
                    for w in range(bj * c, bj * c + c):
                        out[u, w] = l0 if V[u, w] else -1
                continue
            # distinct labels >= 0, descending
            k = 0
            for v in nbs:
                if v < 0:
                    continue
                dup = False
                for t in range(k):
                    if cand[t] == v:
                        dup = True
                if not dup:
                    cand[k] = v
                    k += 1
            for a in range(1, k):  # insertion sort, descending
                v = cand[a]
                b = a - 1
                while b >= 0 and cand[b] < v:
                    cand[b + 1] = cand[b]
                    b -= 1
                cand[b + 1] = v
            for u in range(bi * c, bi * c + c):
                for w in range(bj * c, bj * c + c):
                    x, y, z = P[0, u, w], P[1, u, w], P[2, u, w]
                    nrm = np.sqrt(x * x + y * y + z * z)
                    if nrm < c12:
                        nrm = c12
                    best = np.inf
                    bl = -1
                    for t in range(k):
                        q = cand[t]
                        tq = typ[q]
                        if tq == 5:
                            continue
                        n0, n1, n2 = n[q, 0], n[q, 1], n[q, 2]
                        ndot = n0 * x + n1 * y + n2 * z
                        if tq == 1:
                            qx, qy, qz = x - o[q, 0], y - o[q, 1], z - o[q, 2]
                            al = n0 * qx + n1 * qy + n2 * qz
                            rx, ry, rz = qx - al * n0, qy - al * n1, qz - al * n2
                            res = abs(np.sqrt(rx * rx + ry * ry + rz * rz) - r[q])
                        else:
                            res = abs(ndot + d[q])
                        sgi = sg[u, w]
                        if tq == 0:
                            ci = abs(ndot) / nrm
                            if ci < c02:
                                ci = c02
                            sgi = sgi * ci
                        tb = sgi if sgi > s[q] else s[q]
                        if not (res > kpx * tb) and res < best:
                            best = res
                            bl = q
                    out[u, w] = bl if (bl >= 0 and V[u, w]) else -1
    return out


def _hue_histograms_kernel(key, hsv, S, n_bins):
    """Per label ``1..S`` of ``key (N,)`` (0 = none): hue-bin counts ``(S+1,n_bins)``, saturation
    sums per bin and value sums ``(S+1,)`` of ``hsv (N,3)`` (hue in degrees), in pixel order."""
    cnt = np.zeros((S + 1, n_bins), np.int64)
    s_sum = np.zeros((S + 1, n_bins))
    v_sum = np.zeros(S + 1)
    f = n_bins / 360.0
    for i in range(key.size):
        k = key[i]
        if k == 0:
            continue
        b = np.int64(hsv[i, 0] * f)
        if b > n_bins - 1:
            b = n_bins - 1
        cnt[k, b] += 1
        s_sum[k, b] += hsv[i, 1]
        v_sum[k] += hsv[i, 2]
    return cnt, s_sum, v_sum


def _label_index_kernel(key, S, W):
    """Counting sort of the labelled pixels of ``key (N,)`` (label + 1, 0 = none): the pixel
    indices grouped by label (ascending within each, = a stable argsort without label 0), the
    offsets ``(S+1,)`` into it and every label's bounding box ``(S, 4)`` = ``(x, y, w, h)``
    (``cv2.boundingRect``; zeros for empty labels)."""
    cnt = np.zeros(S + 1, np.int64)
    for i in range(key.size):
        cnt[key[i]] += 1
    off = np.zeros(S + 1, np.int64)
    for k in range(1, S):
        off[k] = off[k - 1] + cnt[k]
    off[S] = off[S - 1] + cnt[S] if S > 0 else 0
    order = np.empty(key.size - cnt[0], np.int64)
    pos = off[:S].copy()
    r0 = np.full(S, 1 << 30, np.int64)
    c0 = np.full(S, 1 << 30, np.int64)
    r1 = np.full(S, -1, np.int64)
    c1 = np.full(S, -1, np.int64)
    H = key.size // W
    for r in range(H):
        for c in range(W):
            i = r * W + c
            k = key[i]
            if k == 0:
                continue
            k -= 1
            order[pos[k]] = i
            pos[k] += 1
            if r < r0[k]:
                r0[k] = r
            r1[k] = r
            if c < c0[k]:
                c0[k] = c
            if c > c1[k]:
                c1[k] = c
    box = np.zeros((S, 4), np.int64)
    for k in range(S):
        if r1[k] >= 0:
            box[k, 0], box[k, 1], box[k, 2], box[k, 3] = c0[k], r0[k], c1[k] - c0[k] + 1, r1[k] - r0[k] + 1
    return order, off, box


def _component_inliers_kernel(cid, pts, sel, sigf, pn, pd, planar, rms, k_px):
    """:func:`.classify._add_component_planes`' inlier mask ``(M,)`` (bool): the points ``pts (3,M)``
    of components ``cid (M,)`` (pixels ``sel``) that are ``planar`` and lie within ``k_px
    max(sigma, rms)`` of their component's plane ``pn (R,3)``, ``pd (R,)`` (the tensor code's
    operations in its order)."""
    M = cid.size
    out = np.zeros(M, np.bool_)
    for j in range(M):
        k = cid[j]
        if not planar[k]:
            continue
        res = pn[k, 0] * pts[0, j] + pn[k, 1] * pts[1, j] + pn[k, 2] * pts[2, j] + pd[k]
        out[j] = abs(res) <= k_px * max(sigf[sel[j]], rms[k])
    return out


def _cell_moments_kernel(P, V, c, Hc, Wc):
    """Per-block moments of :func:`.cells.cell_stats`: ``P (3,Hc*c,Wc*c)`` points, ``V`` bool of the
    same size; pixel counts ``(Hc,Wc)``, centroids ``(Hc,Wc,3)`` and centred scatters / n
    ``(Hc,Wc,3,3)``, float64 (sums in float64, centred on the block's mean). Row-major passes over
    each band of ``c`` rows: the sums, then the centred products."""
    n = np.zeros((Hc, Wc))
    mu = np.zeros((Hc, Wc, 3))
    cov = np.zeros((Hc, Wc, 3, 3))
    W = Wc * c
    acc = np.zeros((Wc, 6))
    for bi in range(Hc):
        r0 = bi * c
        cnt = n[bi]
        m = mu[bi]
        for i in range(r0, r0 + c):
            for j in range(W):
                if V[i, j]:
                    bj = j // c
                    cnt[bj] += 1.0
                    m[bj, 0] += P[0, i, j]
                    m[bj, 1] += P[1, i, j]
                    m[bj, 2] += P[2, i, j]
        for bj in range(Wc):
            k = max(cnt[bj], 1.0)
            m[bj, 0] /= k
            m[bj, 1] /= k
            m[bj, 2] /= k
        acc[:] = 0.0
        for i in range(r0, r0 + c):
            for j in range(W):
                if V[i, j]:
                    bj = j // c
                    dx, dy, dz = P[0, i, j] - m[bj, 0], P[1, i, j] - m[bj, 1], P[2, i, j] - m[bj, 2]
                    acc[bj, 0] += dx * dx
                    acc[bj, 1] += dx * dy
                    acc[bj, 2] += dx * dz
                    acc[bj, 3] += dy * dy
                    acc[bj, 4] += dy * dz
                    acc[bj, 5] += dz * dz
        for bj in range(Wc):
            k = cnt[bj]
            if k == 0:
                continue
            cv = cov[bi, bj]
            cv[0, 0], cv[0, 1], cv[0, 2] = acc[bj, 0] / k, acc[bj, 1] / k, acc[bj, 2] / k
            cv[1, 0], cv[1, 1], cv[1, 2] = acc[bj, 1] / k, acc[bj, 3] / k, acc[bj, 4] / k
            cv[2, 0], cv[2, 1], cv[2, 2] = acc[bj, 2] / k, acc[bj, 4] / k, acc[bj, 5] / k
    return n, mu, cov


def _sym3(a00, a01, a02, a11, a12, a22, lam, vec):
    """:func:`.cells.sym3_eig` of one symmetric 3x3 matrix: eigenvalues ascending into ``lam (3,)``,
    the smallest one's eigenvector into ``vec (3,)`` (the same closed form)."""
    q = (a00 + a11 + a22) / 3
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2 * p1
    p = np.sqrt(max(p2 / 6, 1e-300))
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    den = 2 * p ** 3
    if den == 0.0:  # as the tensor form: 0/0 = nan (a multiple of I), +-inf -> +-1
        r = np.nan if det == 0.0 else (1.0 if det > 0 else -1.0)
    else:
        r = min(max(det / den, -1.0), 1.0)
    phi = np.arccos(r) / 3
    lmax = q + 2 * p * np.cos(phi)
    lmin = q + 2 * p * np.cos(phi + 2 * np.pi / 3)
    lam[0], lam[1], lam[2] = lmin, 3 * q - lmax - lmin, lmax
    r00, r11, r22 = a00 - lmin, a11 - lmin, a22 - lmin
    # cross products of the rows of (A - lmin I)
    c01x, c01y, c01z = a01 * a12 - a02 * r11, a02 * a01 - r00 * a12, r00 * r11 - a01 * a01
    c02x, c02y, c02z = a01 * r22 - a02 * a12, a02 * a02 - r00 * r22, r00 * a12 - a01 * a02
    c12x, c12y, c12z = r11 * r22 - a12 * a12, a12 * a02 - a01 * r22, a01 * a12 - r11 * a02
    n01 = c01x * c01x + c01y * c01y + c01z * c01z
    n02 = c02x * c02x + c02y * c02y + c02z * c02z
    n12 = c12x * c12x + c12y * c12y + c12z * c12z
    if n01 >= n02 and n01 >= n12:
        vx, vy, vz = c01x, c01y, c01z
    elif n02 >= n12:
        vx, vy, vz = c02x, c02y, c02z
    else:
        vx, vy, vz = c12x, c12y, c12z
    nv = np.sqrt(vx * vx + vy * vy + vz * vz)
    if nv > 0:
        vec[0], vec[1], vec[2] = vx / nv, vy / nv, vz / nv
    else:
        vec[0], vec[1], vec[2] = 0.0, 0.0, 1.0


def _cell_planes_kernel(n, mu, cov, n_min):
    """:func:`.cells._cell_planes`, :func:`.cells.box_moments` and the eigen solutions of the 3x3
    block neighbourhoods in one pass over the block grid (``n (Hc,Wc)``, ``mu (Hc,Wc,3)``, ``cov
    (Hc,Wc,3,3)``, float64; ``n_min`` = the minimum count of a block that counts)."""
    Hc, Wc = n.shape
    ok = np.zeros((Hc, Wc), np.bool_)
    nrm = np.zeros((Hc, Wc, 3))
    lam = np.zeros((Hc, Wc, 3))
    rms = np.zeros((Hc, Wc))
    S = np.zeros((Hc, Wc, 10))  # the blocks' raw moments (count, sums, second moments), ok blocks only
    s1 = np.zeros((Hc, Wc, 3))  # ... and as grg._cell_moments' full sums (the same values)
    s2 = np.zeros((Hc, Wc, 3, 3))
    # the eigen solutions of the two constant cases, once (a re-split mosaic is mostly empty blocks):
    # the unit scatter of a block that does not count and the zero scatter of an empty neighbourhood
    lam_i, vec_i = np.zeros(3), np.zeros(3)
    _sym3(1.0, 0.0, 0.0, 1.0, 0.0, 1.0, lam_i, vec_i)
    lam_z, vec_z = np.zeros(3), np.zeros(3)
    _sym3(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, lam_z, vec_z)
    for i in range(Hc):
        for j in range(Wc):
            ok[i, j] = n[i, j] >= n_min
            C = cov[i, j]
            if ok[i, j]:
                _sym3(C[0, 0], C[0, 1], C[0, 2], C[1, 1], C[1, 2], C[2, 2], lam[i, j], nrm[i, j])
            else:
                lam[i, j, :] = lam_i
                nrm[i, j, :] = vec_i
            m = mu[i, j]
            if nrm[i, j, 0] * m[0] + nrm[i, j, 1] * m[1] + nrm[i, j, 2] * m[2] > 0:
                nrm[i, j, 0], nrm[i, j, 1], nrm[i, j, 2] = -nrm[i, j, 0], -nrm[i, j, 1], -nrm[i, j, 2]
            rms[i, j] = np.sqrt(max(lam[i, j, 0], 0.0))
            w = n[i, j] if ok[i, j] else 0.0
            S[i, j, 0] = w
            for a in range(3):
                S[i, j, 1 + a] = m[a] * w
            t = 4
            for a in range(3):
                s1[i, j, a] = S[i, j, 1 + a]
                for b in range(a, 3):  # the upper triangle: 00 01 02 11 12 22
                    S[i, j, t] = (C[a, b] + m[a] * m[b]) * w
                    s2[i, j, a, b] = S[i, j, t]
                    s2[i, j, b, a] = S[i, j, t]  # (C is symmetric: the same value)
                    t += 1
    bmu = np.zeros((Hc, Wc, 3))
    blam = np.zeros((Hc, Wc, 3))
    bvec = np.zeros((Hc, Wc, 3))
    acc = np.zeros(10)
    for i in range(Hc):
        for j in range(Wc):
            acc[:] = 0.0
            for di in range(-1, 2):
                for dj in range(-1, 2):
                    y, x = i + di, j + dj
                    # a block that does not count adds zeros (skipped: the same sums; most blocks
                    # of a re-split mosaic are empty)
                    if 0 <= y < Hc and 0 <= x < Wc and S[y, x, 0] != 0.0:
                        for t in range(10):
                            acc[t] += S[y, x, t]
            nb = max(acc[0], 1e-12)
            mx, my, mz = acc[1] / nb, acc[2] / nb, acc[3] / nb
            bmu[i, j, 0], bmu[i, j, 1], bmu[i, j, 2] = mx, my, mz
            if acc[0] == 0.0:  # no block that counts: every sum is zero, and so are the eigen solution's inputs
                blam[i, j, :] = lam_z
                bvec[i, j, :] = vec_z
                continue
            _sym3(acc[4] / nb - mx * mx, acc[5] / nb - mx * my, acc[6] / nb - mx * mz, acc[7] / nb - my * my,
                  acc[8] / nb - my * mz, acc[9] / nb - mz * mz, blam[i, j], bvec[i, j])
    return ok, nrm, lam, rms, bmu, blam, bvec, S[:, :, 0].copy(), s1, s2


def _cell_border_pairs_kernel(Lc):
    """:func:`.graph._cell_border_pairs` of the block labels ``Lc (Hc,Wc)``: the flat indices of the
    4-neighbour pairs of different labels, both ``>= 0``, in its order (the row pairs ``(p, p+1)``
    in raster order, then the column pairs ``(p, p+Wc)``). Returns ``(a, b)`` int64."""
    Hc, Wc = Lc.shape
    a = np.empty(2 * Hc * Wc, np.int64)
    b = np.empty(2 * Hc * Wc, np.int64)
    m = 0
    for i in range(Hc):
        for j in range(Wc - 1):
            la, lb = Lc[i, j], Lc[i, j + 1]
            if la != lb and la >= 0 and lb >= 0:
                a[m], b[m] = i * Wc + j, i * Wc + j + 1
                m += 1
    for i in range(Hc - 1):
        for j in range(Wc):
            la, lb = Lc[i, j], Lc[i + 1, j]
            if la != lb and la >= 0 and lb >= 0:
                a[m], b[m] = i * Wc + j, (i + 1) * Wc + j
                m += 1
    return a[:m].copy(), b[:m].copy()


def _grow_rings_kernel(Lf, fidx, nb, inb, mu_f, n_f, tol_f, ca_f, pn, pd, rings):
    """Up to ``rings`` rings of :func:`.grg._grow_cells` with fixed segment planes ``pn (R,3)``,
    ``pd (R,)``: every free candidate block ``fidx`` (4-neighbours ``nb``, in the image ``inb``)
    joins the neighbouring segment whose plane its centroid fits best (``|n.mu + d| <= tol``, normal
    cosine ``> ca``; the first of equal minima), decided on the ring's starting labels; ``Lf`` is
    updated in place. Returns the candidates left (a mask over ``fidx``) and whether growing stops
    (a ring with fewer than 3 joins or no candidates left)."""
    F = fidx.size
    alive = np.ones(F, np.bool_)
    newl = np.empty(F, np.int64)
    n_alive = F
    for _ in range(rings):
        ng = 0
        for i in range(F):
            newl[i] = -1
            if not alive[i]:
                continue
            best = np.inf
            bl = -1
            for k in range(4):
                if not inb[i, k]:
                    continue
                ln = Lf[nb[i, k]]
                if ln < 0:
                    continue
                res = abs(pn[ln, 0] * mu_f[i, 0] + pn[ln, 1] * mu_f[i, 1] + pn[ln, 2] * mu_f[i, 2] + pd[ln])
                cosang = pn[ln, 0] * n_f[i, 0] + pn[ln, 1] * n_f[i, 1] + pn[ln, 2] * n_f[i, 2]
                if res <= tol_f[i] and cosang > ca_f[i] and res < best:
                    best = res
                    bl = ln
            if bl >= 0:
                newl[i] = bl
                ng += 1
        if ng == 0:
            return alive, True
        for i in range(F):
            if newl[i] >= 0:
                Lf[fidx[i]] = newl[i]
                alive[i] = False
        n_alive -= ng
        if ng < 3 or n_alive == 0:
            return alive, True
    return alive, False


def _region_moments_kernel(L, n, s1, s2, R):
    """Summed block moments of the regions ``L (N,)`` in ``[-1, R)``: ``n (N,)``, ``s1 (N,3)``,
    ``s2 (N,9)`` -> ``(R,)``, ``(R,3)``, ``(R,9)``, accumulated in block order (as ``index_add_``)."""
    m0 = np.zeros(R)
    m1 = np.zeros((R, 3))
    m2 = np.zeros((R, 9))
    for i in range(L.size):
        k = L[i]
        if k < 0:
            continue
        m0[k] += n[i]
        for a in range(3):
            m1[k, a] += s1[i, a]
        for a in range(9):
            m2[k, a] += s2[i, a]
    return m0, m1, m2


def _smooth_pairs_kernel(pa, pb, inv, P, L, sg, nt, dt_, rms, kp, inner, E):
    """The smooth-border count of :func:`.graph.merge_segments`: for every border pixel pair
    ``(pa, pb)`` of edge ``inv``, both pixels fit the union plane ``nt[inv], dt_[inv]`` within
    ``kp max(sg, rms)`` (points' dtype), each also through one of its ``inner`` same-segment pixels
    further inside along the pair's direction. Returns the count per edge ``(E,)`` float64; pairs
    of edge ``-1`` are skipped."""
    N = L.size
    out = np.zeros(E)
    for i in range(pa.size):
        a, b, e = pa[i], pb[i], inv[i]
        if e < 0:
            continue
        n0, n1, n2, d0 = nt[e, 0], nt[e, 1], nt[e, 2], dt_[e]
        tol = kp * max(sg[a], rms[e])
        ra = abs(P[0, a] * n0 + P[1, a] * n1 + P[2, a] * n2 + d0) <= tol
        rb = abs(P[0, b] * n0 + P[1, b] * n1 + P[2, b] * n2 + d0) <= tol
        st = b - a
        for k in range(1, inner + 1):
            if ra and rb:
                break
            qa = min(max(a - k * st, 0), N - 1)
            qb = min(max(b + k * st, 0), N - 1)
            if not ra and L[qa] == L[a]:
                ra = abs(P[0, qa] * n0 + P[1, qa] * n1 + P[2, qa] * n2 + d0) <= tol
            if not rb and L[qb] == L[b]:
                rb = abs(P[0, qb] * n0 + P[1, qb] * n1 + P[2, qb] * n2 + d0) <= tol
        if ra and rb:
            out[e] += 1.0
    return out


def _uf_root(par, a):
    """The root of ``a`` in the union-find forest ``par`` (path halving)."""
    while par[a] != a:
        par[a] = par[par[a]]
        a = par[a]
    return a


def _edge_components_kernel(E0, E1, R):
    """Connected components of the undirected graph on ``R`` nodes with edges ``(E0[i], E1[i])``
    (union-find, the lower root wins): ``(count, comp (R,) int64)``, numbered in the order of each
    component's lowest node (as scipy.sparse.csgraph.connected_components numbers them)."""
    par = np.arange(R)
    for i in range(E0.size):
        a, b = _uf_root(par, E0[i]), _uf_root(par, E1[i])
        if a < b:
            par[b] = a
        elif b < a:
            par[a] = b
    comp = np.empty(R, np.int64)
    nc = 0
    for i in range(R):  # a root is its component's lowest node: it comes first
        r = i
        while par[r] != r:
            r = par[r]
        if r == i:
            comp[i] = nc
            nc += 1
        else:
            comp[i] = comp[r]
    return nc, comp


def _border_step_kernel(P, L, lut, pa, pb, inv, E, na_, da_, inner):
    """The band sums of :func:`.graph.border_step` in one pass: ``(s_hl, c_hl, s_lh, c_lh)`` (E,)
    float64 (residuals in the points' dtype, summed in float64 in the torch code's order: band
    ``k`` of all pairs before band ``k + 1``; pairs of edge ``-1`` skipped). ``lut`` maps the labels
    ``L`` to merged ids, ``na_ (R,3)``/``da_ (R,)`` are the planes by merged id in the points' dtype."""
    N = L.size
    s_hl = np.zeros(E)
    s_lh = np.zeros(E)
    c_hl = np.zeros(E)
    c_lh = np.zeros(E)
    for k in range(1, inner + 1):
        for i in range(pa.size):
            e = inv[i]
            if e < 0:
                continue
            a, b = pa[i], pb[i]
            st = b - a
            qa = min(max(a - k * st, 0), N - 1)
            qb = min(max(b + k * st, 0), N - 1)
            A, B = lut[L[a]], lut[L[b]]
            ok_a = L[qa] == L[a]
            ok_b = L[qb] == L[b]
            r_ab = 0.0
            r_ba = 0.0
            if ok_b:
                r_ab = np.float64(P[0, qb] * na_[A, 0] + P[1, qb] * na_[A, 1] + P[2, qb] * na_[A, 2] + da_[A])
            if ok_a:
                r_ba = np.float64(P[0, qa] * na_[B, 0] + P[1, qa] * na_[B, 1] + P[2, qa] * na_[B, 2] + da_[B])
            fa = 1.0 if ok_a else 0.0
            fb = 1.0 if ok_b else 0.0
            if A > B:  # flip: the higher id's band is A's
                s_hl[e] += r_ba
                c_hl[e] += fa
                s_lh[e] += r_ab
                c_lh[e] += fb
            else:
                s_hl[e] += r_ab
                c_hl[e] += fb
                s_lh[e] += r_ba
                c_lh[e] += fa
    return s_hl, c_hl, s_lh, c_lh


def _noise_at(x, zk, nk, sa, s0, large, ok, sl):
    """:meth:`.cells.NoiseModel.__call__` at one float64 depth ``x`` (:func:`_noise_kernel`; ``ok``,
    ``sl`` from :func:`_ramp_slopes`)."""
    K = zk.size
    if K == 1:
        nu = nk[0]
    elif large:
        nu = _nu_ramps(x, zk, sl, ok, nk[0])
    else:
        i = K
        for t in range(K):  # searchsorted (left): the first bin edge >= x
            if zk[t] >= x:
                i = t
                break
        if i < 1:
            i = 1
        elif i > K - 1:
            i = K - 1
        z0, z1 = zk[i - 1], zk[i]
        dz = z1 - z0
        if dz < 1e-12:
            dz = 1e-12
        w = (x - z0) / dz
        if w < 0.0:
            w = 0.0
        elif w > 1.0:
            w = 1.0
        nu = nk[i - 1] * (1.0 - w) + nk[i] * w
    return nu * ((sa * x) * x + s0)


def _noise_kernel(z, zk, nk, sa, s0, large):
    """:meth:`.cells.NoiseModel.__call__` on a float64 array ``z`` (the same operations in the same
    order: ``nu(z)`` piecewise linear between the bins ``zk``/``nk``, times ``s0 + sa z^2``).
    ``large``: ``nu`` as the tensor code computes it for more than 4096 values (a sum of clamped
    ramps), else by the bin search."""
    ok, sl = _ramp_slopes(zk, nk)
    out = np.empty(z.size)
    for j in range(z.size):
        out[j] = _noise_at(z[j], zk, nk, sa, s0, large, ok, sl)
    return out


def _cos_inc(n0, n1, n2, p0, p1, p2, nr):
    """:func:`.cells.cos_incidence` of one normal and point with the point's norm ``nr`` (as torch
    computes it; NaN stays NaN, as ``clamp_min``)."""
    if nr < 1e-12:
        nr = 1e-12
    c = abs(n0 * p0 + n1 * p1 + n2 * p2) / nr
    if c < 0.2:
        c = 0.2
    return c


def _seed_blocks_kernel(mu, nrm, ok, rms, n, lam, bmu, blam, bvec, nr, nbr, zk, nk, sa, s0, k_rms, nu_ref, th_lo, th_hi):
    """The block tests of :func:`.grg.plane_stage` before its seed labelling, one pass per step
    over the ``(Hc,Wc)`` blocks (float64 statistics of :func:`.cells.cell_prefix`; the noise model's
    bins ``zk``/``nk``, ``sa``, ``s0``): the noise bound ``sig_c`` of every block (noise at its
    centroid times the incidence cosine), planar blocks (RMS within ``k_rms sig_c``), interior
    blocks (planar, all 8 neighbours planar, the 3x3 neighbourhood's plane within the noise too),
    the frame's normal-noise scale (median angle to the planar 4-neighbours of interior blocks in
    units of the predicted normal error ``dn``, over ``nu_ref``, at least 1; 1 below 50 pairs) and
    the interior blocks whose 4-neighbour normals all lie within ``4 dn`` (times the scale, clamped
    to ``[th_lo, th_hi]`` rad). ``nr``, ``nbr``: the norms of ``mu`` and ``bmu`` as torch computes
    them. The tensor code's operations in its order; NaN blocks (empty) compare false as there. Returns ``(sig_c, planar, interior, scale)``."""
    Hc, Wc = ok.shape
    M = Hc * Wc
    zc = np.empty(M)
    zb = np.empty(M)
    for i in range(Hc):
        for j in range(Wc):
            zc[i * Wc + j] = mu[i, j, 2]
            zb[i * Wc + j] = bmu[i, j, 2]
    nzc = _noise_kernel(zc, zk, nk, sa, s0, M > 4096)
    nzb = _noise_kernel(zb, zk, nk, sa, s0, M > 4096)
    sig_c = np.empty((Hc, Wc))
    planar = np.zeros((Hc, Wc), np.bool_)
    bq = np.zeros((Hc, Wc), np.bool_)
    dn = np.empty((Hc, Wc))
    for i in range(Hc):
        for j in range(Wc):
            sc = nzc[i * Wc + j] * _cos_inc(nrm[i, j, 0], nrm[i, j, 1], nrm[i, j, 2], mu[i, j, 0], mu[i, j, 1], mu[i, j, 2], nr[i, j])
            sig_c[i, j] = sc
            planar[i, j] = ok[i, j] and rms[i, j] <= k_rms * sc
            sb = nzb[i * Wc + j] * _cos_inc(bvec[i, j, 0], bvec[i, j, 1], bvec[i, j, 2], bmu[i, j, 0], bmu[i, j, 1], bmu[i, j, 2], nbr[i, j])
            br = blam[i, j, 0]
            if br < 0.0:
                br = 0.0
            bq[i, j] = np.sqrt(br) <= k_rms * sb
            v = n[i, j] * lam[i, j, 1]
            if v < 1e-18:
                v = 1e-18
            dn[i, j] = sc / np.sqrt(v)
    interior = np.zeros((Hc, Wc), np.bool_)
    for i in range(Hc):
        for j in range(Wc):
            if not (planar[i, j] and bq[i, j]) or i == 0 or j == 0 or i == Hc - 1 or j == Wc - 1:
                continue
            allp = True
            for di in range(-1, 2):
                for dj in range(-1, 2):
                    if not planar[i + di, j + dj]:
                        allp = False
            interior[i, j] = allp
    # normal cosines to the 4-neighbours (+x, -x, +y, -y; 0 outside the grid)
    cs = np.zeros((4, Hc, Wc))
    r = np.empty(4 * M)
    m = 0
    for k in range(4):
        dy = 0 if k < 2 else (1 if k == 2 else -1)
        dx = (1 if k == 0 else -1) if k < 2 else 0
        for i in range(Hc):
            for j in range(Wc):
                i2, j2 = i + dy, j + dx
                if i2 < 0 or i2 >= Hc or j2 < 0 or j2 >= Wc:
                    continue
                c = nrm[i2, j2, 0] * nrm[i, j, 0] + nrm[i2, j2, 1] * nrm[i, j, 1] + nrm[i2, j2, 2] * nrm[i, j, 2]
                cs[k, i, j] = c
                if planar[i2, j2] and interior[i, j]:
                    if c < -1.0:
                        c = -1.0
                    elif c > 1.0:
                        c = 1.0
                    d = dn[i, j]
                    if d < 1e-12:
                        d = 1e-12
                    r[m] = np.arccos(c) / d
                    m += 1
    scale = 1.0
    if m >= 50:
        h = (m - 1) // 2
        scale = max(1.0, np.partition(r[:m], h)[h] / nu_ref)  # the lower median, as torch.median
    for i in range(Hc):
        for j in range(Wc):
            if not interior[i, j]:
                continue
            th = 4.0 * dn[i, j] * scale if scale > 1.0 else 4.0 * dn[i, j]
            if th < th_lo:
                th = th_lo
            if th > th_hi:
                th = th_hi
            ct = np.cos(th)
            for k in range(4):
                if not cs[k, i, j] >= ct:
                    interior[i, j] = False
    return sig_c, planar, interior, scale


def _ramp_slopes(zk, nk):
    """The bins of :meth:`.cells.NoiseModel.nu`'s large-input form: ``ok[t]`` where bin ``t`` is not
    degenerate, its slope ``sl[t] = (nk[t+1] - nk[t]) / (zk[t+1] - zk[t])`` (float64)."""
    K = zk.size
    ok = np.zeros(K, np.bool_)
    sl = np.zeros(K)
    for t in range(K - 1):
        if zk[t + 1] > zk[t]:
            ok[t] = True
            sl[t] = (nk[t + 1] - nk[t]) / (zk[t + 1] - zk[t])
    return ok, sl


def _nu_ramps(x, lo, sl, ok, n0):
    """``nu(x)`` as a sum of clamped ramps: ``n0 + sum_t (clamp(x, lo_t, lo_t+1) - lo_t) sl_t`` over
    the bins ``ok`` (float64, as the tensor code for more than 4096 values)."""
    nu = n0
    for t in range(lo.size - 1):
        if ok[t]:
            c = x
            if c < lo[t]:
                c = lo[t]
            if c > lo[t + 1]:
                c = lo[t + 1]
            nu = nu + (c - lo[t]) * sl[t]
    return nu


def _plane_pairs_kernel(L, z, jump, is_pl, first_new, H, W):
    """The border pairs of :func:`.graph.merge_segments` in one pass: 4-neighbour pixel pairs
    ``(pa, pb)`` (all horizontal pairs row by row, then all vertical ones: the order of
    :func:`.graph._gap_pairs`) with two different labels ``>= 0``, both plane segments (``is_pl``),
    one of them ``>= first_new``, and depth-continuous (``|z_a - z_b| <= jump_a``)."""
    N = H * W
    pa = np.empty(2 * N, np.int64)
    pb = np.empty(2 * N, np.int64)
    m = 0
    for r in range(H):
        for c in range(W - 1):
            a = r * W + c
            la, lb = L[a], L[a + 1]
            if la != lb and la >= 0 and lb >= 0 and max(la, lb) >= first_new and is_pl[la] and is_pl[lb] and abs(z[a] - z[a + 1]) <= jump[a]:
                pa[m] = a
                pb[m] = a + 1
                m += 1
    for a in range(N - W):
        la, lb = L[a], L[a + W]
        if la != lb and la >= 0 and lb >= 0 and max(la, lb) >= first_new and is_pl[la] and is_pl[lb] and abs(z[a] - z[a + W]) <= jump[a]:
            pa[m] = a
            pb[m] = a + W
            m += 1
    return pa[:m].copy(), pb[:m].copy()


def _sub_move_kernel(idx, old, new, P, W, sub, f, m0, m1, m2):
    """:meth:`.grg._SubMoments.move` in one pass, in place on ``m0 (R,)``, ``m1 (R,3)``, ``m2 (R,9)``
    (float64): the pixels ``idx`` on the ``sub`` grid leave their ``old`` label (``-f`` times their
    moments) and join the ``new`` one (``+f``), in the tensor code's order (all departures, then
    all arrivals)."""
    for pass_ in range(2):
        lab_a = old if pass_ == 0 else new
        sgn = -f if pass_ == 0 else f
        for i in range(idx.size):
            q = idx[i]
            if (q // W) % sub != 0 or (q % W) % sub != 0:
                continue
            k = lab_a[i]
            if k < 0:
                continue
            x, y, z = np.float64(P[0, q]), np.float64(P[1, q]), np.float64(P[2, q])
            m0[k] += sgn
            m1[k, 0] += sgn * x
            m1[k, 1] += sgn * y
            m1[k, 2] += sgn * z
            m2[k, 0] += sgn * (x * x)
            m2[k, 1] += sgn * (x * y)
            m2[k, 2] += sgn * (x * z)
            m2[k, 3] += sgn * (y * x)
            m2[k, 4] += sgn * (y * y)
            m2[k, 5] += sgn * (y * z)
            m2[k, 6] += sgn * (z * x)
            m2[k, 7] += sgn * (z * y)
            m2[k, 8] += sgn * (z * z)


def _component_normals_kernel(P, comp, idx, H, W, r):
    """:func:`.classify._component_normals` in one pass: float64 normals ``(M,3)`` (towards the
    camera) at the pixels ``idx`` whose 4 neighbours ``r`` pixels away lie inside the image and in
    the same component of ``comp (H*W,)``, from the point differences ``dv x du`` (points' dtype,
    normalised in it)."""
    out = np.empty((idx.size, 3))
    m = 0
    tiny = np.array([1e-20]).astype(P.dtype)[0]
    for t in range(idx.size):
        q = idx[t]
        rr, cc = q // W, q % W
        if cc < r or cc >= W - r or rr < r or rr >= H - r:
            continue
        c = comp[q]
        if comp[q - r] != c or comp[q + r] != c or comp[q - r * W] != c or comp[q + r * W] != c:
            continue
        du0, du1, du2 = P[0, q + r] - P[0, q - r], P[1, q + r] - P[1, q - r], P[2, q + r] - P[2, q - r]
        dv0, dv1, dv2 = P[0, q + r * W] - P[0, q - r * W], P[1, q + r * W] - P[1, q - r * W], P[2, q + r * W] - P[2, q - r * W]
        n0 = dv1 * du2 - dv2 * du1
        n1 = dv2 * du0 - dv0 * du2
        n2 = dv0 * du1 - dv1 * du0
        nr = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        if nr < tiny:
            nr = tiny
        n0, n1, n2 = n0 / nr, n1 / nr, n2 / nr
        if n0 * P[0, q] + n1 * P[1, q] + n2 * P[2, q] > 0:
            n0, n1, n2 = -n0, -n1, -n2
        out[m, 0], out[m, 1], out[m, 2] = n0, n1, n2
        m += 1
    return out[:m].copy()


def _quadric_uvw_moments_kernel(cid, pts, pmu, e1, e2, pn, R):
    """Per-group normal equations of the quadric fit (:func:`.classify.quadric_test`): with
    ``X = (u^2, uv, v^2, u, v, 1)``, ``A = sum X X^T (R,6,6)``, ``b = sum X w (R,6)``, ``sum w^2 (R,)``,
    summed in point order; the local coordinates computed on the fly: for point
    ``p = pts[:, i]`` of group ``k``, ``q = p - pmu[k]``, ``u = q.e1[k]``, ``v = q.e2[k]``,
    ``w = q.pn[k]`` (float64, summed as the tensor code's row sums)."""
    A = np.zeros((R, 6, 6))
    b = np.zeros((R, 6))
    ww = np.zeros(R)
    X = np.empty(6)
    for i in range(cid.size):
        k = cid[i]
        q0, q1, q2 = pts[0, i] - pmu[k, 0], pts[1, i] - pmu[k, 1], pts[2, i] - pmu[k, 2]
        uu = q0 * e1[k, 0] + q1 * e1[k, 1] + q2 * e1[k, 2]
        vv = q0 * e2[k, 0] + q1 * e2[k, 1] + q2 * e2[k, 2]
        wi = q0 * pn[k, 0] + q1 * pn[k, 1] + q2 * pn[k, 2]
        X[0], X[1], X[2], X[3], X[4], X[5] = uu * uu, uu * vv, vv * vv, uu, vv, 1.0
        for p in range(6):
            b[k, p] += X[p] * wi
            for q in range(p, 6):  # the upper triangle (X[p] X[q] == X[q] X[p] exactly), mirrored below
                A[k, p, q] += X[p] * X[q]
        ww[k] += wi * wi
    for k in range(R):
        for p in range(6):
            for q in range(p):
                A[k, p, q] = A[k, q, p]
    return A, b, ww


def _quadric_test_kernel(cid, pts, pn, pmu, R):
    """:func:`.classify.quadric_test` compiled: the tangent frames of the groups' planes, the normal
    equations (:func:`_quadric_uvw_moments_kernel`), the column-scaled solve with its ``1e-9``
    ridge (LAPACK ``gesv``, as torch), the residual sums and the principal curvatures (``eigh`` of
    the 2x2 Hessians, ordered by magnitude, the first one's direction in 3-D). Returns ``(ww,
    rss_q, k (R,2), t (R,3), sol (R,6), e1 (R,3), e2 (R,3))``."""
    e1 = np.empty((R, 3))
    e2 = np.empty((R, 3))
    for k in range(R):
        n0, n1, n2 = pn[k, 0], pn[k, 1], pn[k, 2]
        t0, t1, t2 = (0.0, 1.0, 0.0) if abs(n0) > 0.9 else (1.0, 0.0, 0.0)
        a0, a1, a2 = n1 * t2 - n2 * t1, n2 * t0 - n0 * t2, n0 * t1 - n1 * t0
        nr = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        if nr < 1e-12:
            nr = 1e-12
        a0, a1, a2 = a0 / nr, a1 / nr, a2 / nr
        e1[k, 0], e1[k, 1], e1[k, 2] = a0, a1, a2
        e2[k, 0], e2[k, 1], e2[k, 2] = n1 * a2 - n2 * a1, n2 * a0 - n0 * a2, n0 * a1 - n1 * a0
    A, bv, ww = _quadric_uvw_moments_kernel(cid, pts, pmu, e1, e2, pn, R)
    sol = np.empty((R, 6))
    rss = np.empty(R)
    kk = np.empty((R, 2))
    t = np.empty((R, 3))
    As = np.empty((6, 6))
    bs = np.empty(6)
    sc = np.empty(6)
    H2 = np.empty((2, 2))
    # a group without points (the curved stage passes the points of its large components only, but
    # all components) has zero sums: the same solve and eigen problem for each, solved once
    e_sol = np.zeros(6)
    e_rss, e_k0, e_k1, e_v0, e_v1 = 0.0, 0.0, 0.0, 0.0, 0.0
    have_e = False
    for k in range(R):
        empty = A[k, 5, 5] == 0.0  # (the count: the constant column's square)
        if empty and have_e:
            for p in range(6):
                sol[k, p] = e_sol[p]
            rss[k] = e_rss
            kk[k, 0], kk[k, 1] = e_k0, e_k1
            for u in range(3):
                t[k, u] = e_v0 * e1[k, u] + e_v1 * e2[k, u]
            continue
        for p in range(6):
            d = A[k, p, p]
            if d < 1e-30:
                d = 1e-30
            sc[p] = np.sqrt(d)
        for p in range(6):
            for q in range(6):
                As[p, q] = A[k, p, q] / (sc[p] * sc[q]) + (1e-9 if p == q else 0.0)
            bs[p] = bv[k, p] / sc[p]
        x = np.linalg.solve(As, bs)
        r = ww[k]
        for p in range(6):
            sol[k, p] = x[p] / sc[p]
        s_ = 0.0
        for p in range(6):
            s_ += sol[k, p] * bv[k, p]
        r = r - s_
        rss[k] = r if r > 0.0 else 0.0
        H2[0, 0], H2[0, 1], H2[1, 0], H2[1, 1] = 2 * sol[k, 0], sol[k, 1], sol[k, 1], 2 * sol[k, 2]
        lam, vec = np.linalg.eigh(H2)
        i0, i1 = (1, 0) if abs(lam[1]) < abs(lam[0]) else (0, 1)
        kk[k, 0], kk[k, 1] = lam[i0], lam[i1]
        v0, v1 = vec[0, i0], vec[1, i0]
        for u in range(3):
            t[k, u] = v0 * e1[k, u] + v1 * e2[k, u]
        if empty:
            for p in range(6):
                e_sol[p] = sol[k, p]
            e_rss, e_k0, e_k1, e_v0, e_v1 = rss[k], kk[k, 0], kk[k, 1], v0, v1
            have_e = True
    return ww, rss, kk, t, sol, e1, e2


def _pixels_in_kernel(lab, lut):
    """Ascending flat indices of the entries of ``lab`` (int64, any shape, flattened) with
    ``lut[lab]`` true (``np.flatnonzero(np.take(lut, lab))`` in one pass and a fill)."""
    L = lab.reshape(-1)
    out = np.empty(L.size, np.int64)  # one pass into a buffer of the image's size, then the hits
    j = 0
    for i in range(L.size):
        if lut[L[i]]:
            out[j] = i
            j += 1
    return out[:j].copy()


def _label_sizes_kernel(L, R):
    """Pixels per label ``(R,)`` int64 of the labels ``L`` (int64, any shape, flattened; ``-1`` and
    labels ``>= R`` not counted), in one pass."""
    Lf = L.reshape(-1)
    out = np.zeros(R, np.int64)
    for i in range(Lf.size):
        k = Lf[i]
        if 0 <= k < R:
            out[k] += 1
    return out


def _remap_kernel(L, table):
    """``table[L]`` (``-1`` stays ``-1``) of the labels ``L`` (int64, any shape; every label
    ``>= 0`` below ``table``'s size), in one pass; the result has ``L``'s shape."""
    Lf = L.reshape(-1)
    out = np.empty(Lf.size, np.int64)
    n = table.size
    for i in range(Lf.size):
        k = Lf[i]
        if k >= n:
            raise IndexError("a label beyond the table")
        out[i] = table[k] if k >= 0 else -1
    return out.reshape(L.shape)


def _free_components_kernel(pix, z, jump, L, H, W, P, sig, n_big):
    """:func:`.classify._free_components` from the valid pixels ``pix`` (ascending flat indices):
    those unlabelled in ``L`` and next to no depth jump (a 4-neighbour pair is a jump where
    ``|z_p - z_q| > jump`` of its right / lower pixel; both pixels are cut), their 4-connected
    components numbered in raster order of their first pixel (as OpenCV's labels; a union-find over
    the pixels), the components' statistics (``[left, top, width, height, area]`` in
    ``cv2.CC_STAT_*`` order; row 0, the background, not filled), then the pixels (ascending) of the
    components of at least ``n_big`` pixels, their component ids (0-based), points as float64 and
    the image of their noise bounds (0 elsewhere). Returns ``(n labels incl. background, comp (H*W,)
    int32, stats (n,5) int32, sel, cid, pts (3,M), sigf (H*W,))``."""
    N = H * W
    K = pix.size
    keep = np.empty(K, np.int64)
    kr = np.empty(K, np.int64)  # the kept pixels' rows (pix is ascending: the row only moves forward)
    m = 0
    r = 0
    for t in range(K):
        p = pix[t]
        if L[p] >= 0:
            continue
        while p >= (r + 1) * W:
            r += 1
        c = p - r * W
        zp = z[p]
        if c < W - 1 and abs(z[p + 1] - zp) > jump[p + 1]:
            continue
        if c > 0 and abs(zp - z[p - 1]) > jump[p]:
            continue
        if r < H - 1 and abs(z[p + W] - zp) > jump[p + W]:
            continue
        if r > 0 and abs(zp - z[p - W]) > jump[p]:
            continue
        keep[m] = p
        kr[m] = r
        m += 1
    q = keep[:m]
    par = np.arange(m)
    up = 0  # q is ascending: the position of the pixel above (p - W) only moves forward
    for t in range(m):
        p = q[t]
        c = p - kr[t] * W
        for k in range(2):  # the left, then the upper neighbour, where it is in q
            u = -1
            if k == 0:
                if c > 0 and t > 0 and q[t - 1] == p - 1:
                    u = t - 1
            elif p >= W:
                while up < t and q[up] < p - W:
                    up += 1
                if up < t and q[up] == p - W:
                    u = up
            if u >= 0:
                a, b = _uf_root(par, t), _uf_root(par, u)
                if a != b:
                    if a < b:
                        par[b] = a
                    else:
                        par[a] = b
    lab = np.zeros(m, np.int64)
    root_id = np.zeros(m, np.int64)
    n = 1
    for t in range(m):
        rt = _uf_root(par, t)
        if root_id[rt] == 0:
            root_id[rt] = n
            n += 1
        lab[t] = root_id[rt]
    comp = np.zeros(N, np.int32)
    stats = np.zeros((n, 5), np.int32)
    x0 = np.full(n, W, np.int64)
    y0 = np.full(n, H, np.int64)
    x1 = np.full(n, -1, np.int64)
    y1 = np.full(n, -1, np.int64)
    area = np.zeros(n, np.int64)
    for t in range(m):
        p, k = q[t], lab[t]
        comp[p] = k
        r = kr[t]
        c = p - r * W
        area[k] += 1
        if c < x0[k]:
            x0[k] = c
        if c > x1[k]:
            x1[k] = c
        if r < y0[k]:
            y0[k] = r
        y1[k] = r
    big = np.zeros(n, np.bool_)
    nb_ = 0
    for k in range(1, n):
        stats[k, 0], stats[k, 1] = x0[k], y0[k]
        stats[k, 2], stats[k, 3] = x1[k] - x0[k] + 1, y1[k] - y0[k] + 1
        stats[k, 4] = area[k]
        if area[k] >= n_big:
            big[k] = True
            nb_ += area[k]
    sel = np.empty(nb_, np.int64)
    cid = np.empty(nb_, np.int64)
    pts = np.empty((3, nb_))
    sigf = np.zeros(N)
    j = 0
    for t in range(m):
        k = lab[t]
        if big[k]:
            p = q[t]
            sel[j] = p
            cid[j] = k - 1
            pts[0, j] = P[0, p]
            pts[1, j] = P[1, p]
            pts[2, j] = P[2, p]
            sigf[p] = np.float64(sig[p])
            j += 1
    return n, comp, stats, sel, cid, pts, sigf


def _quantile_sorted(x, q):
    """``torch.quantile(x, q)`` (linear interpolation) of the ascending array ``x``."""
    pos = q * (x.size - 1)
    lo = int(np.floor(pos))
    hi = int(np.ceil(pos))
    w = pos - lo
    a, b = x[lo], x[hi]
    return a + w * (b - a) if w < 0.5 else b - (b - a) * (1.0 - w)


def _estimate_noise_kernel(mu, nrm, rms, n, ok, nr, sa, s0, q, n_bins, lo, hi):
    """:func:`.cells.estimate_noise` of one frame's ``(Hc,Wc)`` block statistics (float64; ``nr``
    the centroids' norms as torch computes them): the ratios ``rms / (sigma_model(z) cos_i)`` of the
    filled blocks (the tensor code's operations in its order), then :func:`_noise_bins`."""
    Hc, Wc = ok.shape
    M = 0
    for i in range(Hc):
        for j in range(Wc):
            if ok[i, j] and n[i, j] > 0:
                M += 1
    z = np.empty(M)
    ratio = np.empty(M)
    t = 0
    for i in range(Hc):
        for j in range(Wc):
            if ok[i, j] and n[i, j] > 0:
                zz = mu[i, j, 2]
                ci = _cos_inc(nrm[i, j, 0], nrm[i, j, 1], nrm[i, j, 2], mu[i, j, 0], mu[i, j, 1], mu[i, j, 2], nr[i, j])
                z[t] = zz
                ratio[t] = rms[i, j] / ((s0 + sa * zz * zz) * ci)
                t += 1
    return _noise_bins(z, ratio, q, n_bins, lo, hi)


def _one_noise_bin(z_med, ratio, q, lo, hi):
    """:func:`_noise_bins`' one-bin model: the median depth ``z_med`` and the ``q``-quantile of all
    the ratios, clamped to ``[lo, hi]``."""
    return np.array([z_med]), np.array([min(max(_quantile_sorted(np.sort(ratio), q), lo), hi)])


def _noise_bins(z, ratio, q, n_bins, lo, hi):
    """The bins of :func:`.cells.estimate_noise` from the filled blocks' depths ``z (M,)`` and noise
    ratios ``(M,)``: sorted by depth into ``n_bins`` chunks (as ``torch.tensor_split``; one bin below
    ``40 n_bins`` blocks), each bin's median depth (the lower median, as torch) and ``q``-quantile
    of the ratios (clamped to ``[lo, hi]``); one bin when their spread is below 1.3x. Returns
    ``(zk, nuk)`` (empty without blocks)."""
    M = z.size
    if M == 0:
        return np.empty(0), np.empty(0)
    nb = n_bins if M >= 40 * n_bins else 1
    if nb == 1:
        return _one_noise_bin(np.sort(z)[(M - 1) // 2], ratio, q, lo, hi)
    order = np.argsort(z, kind="mergesort")
    zs = z[order]  # (the sorted depths: np.sort's values)
    rs = ratio[order]
    zk = np.empty(nb)
    nuk = np.empty(nb)
    base, extra = M // nb, M % nb
    a = 0
    for k in range(nb):
        m = base + (1 if k < extra else 0)
        zk[k] = zs[a + (m - 1) // 2]  # zs is sorted: the chunk's lower median
        nuk[k] = min(max(_quantile_sorted(np.sort(rs[a:a + m]), q), lo), hi)
        a += m
    if nuk.max() / nuk.min() < 1.3:  # one bin (its ratio quantile only now: most frames keep the bins)
        return _one_noise_bin(zs[(M - 1) // 2], ratio, q, lo, hi)
    return zk, nuk


#: helpers compiled into their callers (numba ``inline="always"``): the noise model per value, which
#: the noise kernels call per pixel or point, and the small accumulations shared by several kernels
#: (the moment sums' signed add, the least-squares normal equations of the sphere and cylinder
#: fits). As separately compiled functions (every array argument passed as a structure, no inlining
#: by LLVM) the noise kernel took ~7x as long, the cylinder refinement ~2x, the moment sums up to 2x
#: (``benchmarks/bench_numba_patterns.py``); the other helpers showed no gain and inlining costs
#: compile time (``docs/results_segmentation_speed.md`` rounds 14 and 16). The same operations and results.
INLINE = frozenset({"_noise_at", "_nu_ramps", "_add_signed", "_add_normal_equations", "_mirror_upper"})


#: the fine (2x) pixels of a traced pixel: its four sub-pixel offsets ``(x, y)`` in the order the
#: border following of the 2x image visits them (top-left, bottom-left, bottom-right, top-right)
_FINE_CORNER = np.array([[0, 0], [0, 1], [1, 1], [1, 0]], np.int64)
#: ... the corner its visit starts at, by the direction the coarse chain comes in (0 right, 1 up
#: right, 2 up, 3 up left, 4 left, 5 down left, 6 down, 7 down right; image y down) ...
_FINE_START = np.array([1, 1, 2, 2, 3, 3, 0, 0], np.int64)
#: ... and the corner it ends at, by the direction the coarse chain goes on
_FINE_END = np.array([2, 3, 3, 0, 0, 1, 1, 2], np.int64)
#: the direction code of a step ``(dx, dy)``, at ``[dy + 1, dx + 1]``
_STEP_CODE = np.array([[3, 2, 1], [4, -1, 0], [5, 6, 7]], np.int64)


def _fine_chains_kernel(pts, lens, hier, shifts):
    """The contours ``cv2.findContours(..., RETR_CCOMP, CHAIN_APPROX_SIMPLE)`` gives for the image
    at twice the resolution (nearest neighbour), from the ones it gives at the original resolution
    with ``CHAIN_APPROX_NONE``: ``pts (M,2)`` int32 the concatenated coarse chains ``(x, y)``,
    ``lens (K,)`` their lengths, ``hier (K,4)`` the trace's hierarchy (a contour with a parent is
    a hole border). Every coarse chain pixel becomes the run of its fine sub-pixels from the
    corner that its incoming step gives to the one that its outgoing step gives
    (:data:`_FINE_START`, :data:`_FINE_END`; all four and the first again at a diagonal reversal,
    all four for a lone pixel); the fine chain starts where the fine trace starts (an outer border
    at the top-left sub-pixel of its first pixel, a hole at the top-right one) and keeps the
    points where its direction changes (the start always), as ``CHAIN_APPROX_SIMPLE``.
    ``shifts (K,2)`` is added to the fine points of each contour (the trace's offset; a mosaic
    tile's origin). Returns
    ``(chains (Q,2) int32, offsets (K+1,), twice the areas (K,) int64 (the shoelace sum,
    ``cv2.contourArea`` x 2 exactly), ok)``; ``ok`` false when a start was not found (never seen:
    ``tests/test_segmentation_describe.py`` checks the chains against the 2x trace)."""
    K = lens.size
    M = pts.shape[0]
    starts = np.zeros(K + 1, np.int64)
    for k in range(K):
        starts[k + 1] = starts[k] + lens[k]
    buf = np.empty((5 * M + 4, 2), np.int64)
    out = np.empty((5 * M + 4 * K, 2), np.int32)
    offs = np.zeros(K + 1, np.int64)
    area2 = np.zeros(K, np.int64)
    o = 0
    for k in range(K):
        a, b = starts[k], starts[k + 1]
        n = b - a
        m = 0
        if n == 1:
            for t in range(4):
                buf[m, 0] = 2 * pts[a, 0] + _FINE_CORNER[t, 0]
                buf[m, 1] = 2 * pts[a, 1] + _FINE_CORNER[t, 1]
                m += 1
        else:
            for i in range(n):
                p = a + i
                q = a + (i - 1 if i > 0 else n - 1)
                r = a + (i + 1 if i < n - 1 else 0)
                c_in = _STEP_CODE[pts[p, 1] - pts[q, 1] + 1, pts[p, 0] - pts[q, 0] + 1]
                c_out = _STEP_CODE[pts[r, 1] - pts[p, 1] + 1, pts[r, 0] - pts[p, 0] + 1]
                s0 = _FINE_START[c_in]
                e0 = _FINE_END[c_out]
                cnt = (e0 - s0) % 4 + 1
                if e0 == s0:
                    cnt = 5
                for t in range(cnt):
                    cc = (s0 + t) % 4
                    buf[m, 0] = 2 * pts[p, 0] + _FINE_CORNER[cc, 0]
                    buf[m, 1] = 2 * pts[p, 1] + _FINE_CORNER[cc, 1]
                    m += 1
        sx = 2 * pts[a, 0] + (1 if hier[k, 3] >= 0 else 0)
        sy = 2 * pts[a, 1]
        j0 = -1
        for t in range(m):
            if buf[t, 0] == sx and buf[t, 1] == sy:
                j0 = t
                break
        if j0 < 0:
            return out[:0], offs, area2, False
        o0 = o
        for t in range(m):
            i = (j0 + t) % m
            keep = t == 0 or m <= 2
            if not keep:
                ip = (j0 + t - 1) % m
                iq = (j0 + t + 1) % m
                keep = (buf[i, 0] - buf[ip, 0] != buf[iq, 0] - buf[i, 0]) or (buf[i, 1] - buf[ip, 1] != buf[iq, 1] - buf[i, 1])
            if keep:
                out[o, 0] = buf[i, 0] + shifts[k, 0]
                out[o, 1] = buf[i, 1] + shifts[k, 1]
                o += 1
        acc = 0
        for t in range(o0, o):
            u = t + 1 if t + 1 < o else o0
            acc += np.int64(out[t, 0]) * np.int64(out[u, 1]) - np.int64(out[u, 0]) * np.int64(out[t, 1])
        area2[k] = acc if acc >= 0 else -acc
        offs[k + 1] = o
    return out[:o], offs, area2, True


def _pack_masks_kernel(key, boxes, ids, pos, Hm, Wm):
    """The mosaic of :func:`.contours.label_polygons`: ``(Hm, Wm)`` uint8, 1 where the box
    ``boxes[t] = (c0, r0, w, h)`` of the label image ``key (H,W)`` holds ``ids[t] + 1``, each box
    at ``pos[t] + 1`` (``(row, column)`` of its slot)."""
    out = np.zeros((Hm, Wm), np.uint8)
    for t in range(ids.size):
        c0, r0, w, h = boxes[t, 0], boxes[t, 1], boxes[t, 2], boxes[t, 3]
        v = ids[t] + 1
        y0, x0 = pos[t, 0] + 1, pos[t, 1] + 1
        for i in range(h):
            src = key[r0 + i, c0:c0 + w]
            dst = out[y0 + i, x0:x0 + w]
            for j in range(w):  # branch-free (vectorised)
                dst[j] = np.uint8(src[j] == v)
    return out


def _points_median_kernel(P, sig, idx):
    """The points ``P[:, idx]`` of ``P (3,N)`` as float64 ``(3,n)`` and the lower median of
    ``sig[idx]`` (the value ``torch.median`` returns; ``n`` >= 1)."""
    n = idx.size
    out = np.empty((3, n))
    v = np.empty(n)
    for t in range(n):
        p = idx[t]
        out[0, t] = P[0, p]
        out[1, t] = P[1, p]
        out[2, t] = P[2, p]
        v[t] = sig[p]
    h = (n - 1) // 2
    return out, np.partition(v, h)[h]


def _noise_image_kernel(z, lo, hi, sl, c):
    """:meth:`.cells.NoiseModel.__call__` of a large ``z (N,)`` (its ramp form of ``nu``), in one
    pass and in ``z``'s dtype, operation by operation as the tensor code: ``nu = c[0]`` plus, per
    ramp ``j``, ``(clamp(z, lo[j], hi[j]) - lo[j]) * sl[j]``; then ``nu * (c[2] + (c[1] z) z)``
    (``c = [nu_0, sigma_a, sigma_0]``; all arrays of ``z``'s dtype)."""
    n = z.size
    out = np.empty_like(z)
    c0, c1, c2 = c[0], c[1], c[2]
    for i in range(n):
        out[i] = c0
    for j in range(lo.size):  # one pass per ramp (vectorised), as the tensor code
        a, b, w = lo[j], hi[j], sl[j]
        for i in range(n):
            t = min(max(z[i], a), b)
            out[i] = out[i] + (t - a) * w
    for i in range(n):
        zz = z[i]
        out[i] = out[i] * (c2 + (c1 * zz) * zz)
    return out


def jit_all(namespace: dict, names) -> None:
    """Replaces the functions ``names`` of a module ``namespace`` (its ``globals()``) by their numba
    compilations (cached, nogil; the helpers of :data:`INLINE` inlined into their callers); nothing
    without numba."""
    if _njit is not None:
        for name in names:
            jit = _njit_inline if name in INLINE else _njit
            namespace[name] = jit(namespace[name])


jit_all(globals(), (
    "_quadric_uvw_moments_kernel", "_component_normals_kernel", "_sub_move_kernel",
    "_plane_pairs_kernel", "_ramp_slopes", "_nu_ramps", "_noise_at", "_noise_kernel", "_uf_root",
    "_edge_components_kernel", "_border_step_kernel", "_smooth_pairs_kernel", "_region_moments_kernel",
    "_grow_rings_kernel", "_cell_border_pairs_kernel", "_sym3", "_cell_planes_kernel", "_cell_moments_kernel", "_plane_outliers_kernel",
    "_add_signed", "_add_point", "_move_point", "_symmetrize", "_component_inliers_kernel", "_label_index_kernel",
    "_hue_histograms_kernel", "_pixel_borders_kernel", "_next_front", "_sub_moments_kernel", "_carve_sides_kernel",
    "_bin_moments_kernel", "_fill_kernel", "_score", "_rings_kernel", "_front_kernel",
    "_cos_inc", "_seed_blocks_kernel", "_quadric_test_kernel", "_pixels_in_kernel",
    "_label_sizes_kernel", "_remap_kernel", "_free_components_kernel", "_quantile_sorted", "_one_noise_bin", "_noise_bins", "_estimate_noise_kernel", "_fine_chains_kernel",
    "_pack_masks_kernel", "_points_median_kernel", "_noise_image_kernel",
))


def edge_components(E0, E1, R: int):
    """``(count, comp (R,) int64 tensor)``: connected components of the graph on ``R`` nodes with
    edges ``E0[i] - E1[i]`` (int64 tensors), numbered by each component's lowest node. Compiled
    union-find on the CPU; scipy's ``connected_components`` otherwise (same numbering)."""
    import torch

    dev = E0.device
    if dev.type == "cpu" and available():
        nc, comp = _edge_components_kernel(E0.contiguous().numpy(), E1.contiguous().numpy(), int(R))
        return int(nc), torch.from_numpy(comp)
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    A = coo_matrix((np.ones(int(E0.numel())), (E0.cpu().numpy(), E1.cpu().numpy())), shape=(R, R))
    nc, comp = connected_components(A, directed=False)
    return int(nc), torch.from_numpy(comp.astype(np.int64)).to(dev)


def cell_prefix_numba(P, V, c: int, min_fill: float):
    """:func:`.cells.cell_prefix` on the CPU, compiled: ``(st, bmu, blam, bvec)`` from
    ``P (1,3,H,W)`` / ``V (1,1,H,W)``."""
    import torch
    from .cells import CellStats

    n, mu, cov = cell_moments_numba(P, V, c)
    ok, nrm, lam, rms, bmu, blam, bvec, r0, r1, r2 = _cell_planes_kernel(n[0].numpy(), mu[0].numpy(), cov[0].numpy(), min_fill * c * c)
    t = lambda a: torch.from_numpy(a)[None]  # noqa: E731
    st = CellStats(n=n, mu=mu, cov=cov, normal=t(nrm), rms=t(rms), lam=t(lam), ok=t(ok), cell=int(c),
                   raw=(t(r0), t(r1), t(r2)))
    return st, t(bmu), t(blam), t(bvec)


def cell_moments_numba(P, V, c: int):
    """Block counts ``(1,Hc,Wc)``, centroids ``(1,Hc,Wc,3)`` and centred scatters / n
    ``(1,Hc,Wc,3,3)`` (float64 CPU tensors) of ``P (1,3,H,W)`` / ``V (1,1,H,W)`` in ``c x c`` blocks
    (the image zero-padded to whole blocks, as :func:`.cells.cell_stats`)."""
    import torch

    H, W = P.shape[-2:]
    Hc, Wc = -(-H // c), -(-W // c)
    if H == Hc * c and W == Wc * c:  # whole blocks: no padded copy
        Pn, Vn = np.ascontiguousarray(P[0].numpy()), np.ascontiguousarray(V[0, 0].numpy())
    else:
        Pn = np.zeros((3, Hc * c, Wc * c), P.numpy().dtype)
        Pn[:, :H, :W] = P[0].numpy()
        Vn = np.zeros((Hc * c, Wc * c), np.bool_)
        Vn[:H, :W] = V[0, 0].numpy()
    n, mu, cov = _cell_moments_kernel(Pn, Vn, int(c), Hc, Wc)
    return torch.from_numpy(n)[None], torch.from_numpy(mu)[None], torch.from_numpy(cov)[None]


def front_numba(Lf, H: int, W: int, tk, mv, R: int, Vf):
    """:func:`.grg._reclaim_front` compiled (CPU tensors): one pass over the image."""
    import torch

    return torch.from_numpy(_front_kernel(Lf.numpy(), int(H), int(W), tk.numpy(), mv.numpy(), int(R), Vf.numpy()))


def rings_numba(Lf, cand, Pf, Vf, sig, jump, fixed, tk, mn, md, ms, kp, iters, H, W, R, log, probe=0):
    """:func:`.grg._rings_np` compiled (same arguments, CPU tensors; ``Lf`` updated in place)."""
    import torch

    L_ = Lf.numpy()
    P_ = Pf.numpy()
    dt = P_.dtype
    consts = np.array([kp, 0.2, 1e-24, 1.0, 1e-12], dtype=dt)
    n_ch, px, old, new = _rings_kernel(L_, cand.numpy().astype(np.int64), P_, Vf.numpy(), sig.numpy().astype(dt, copy=False),
                                       jump.numpy().astype(dt, copy=False), fixed.numpy(), tk.numpy(),
                                       mn.numpy().astype(dt, copy=False), md.numpy().astype(dt, copy=False),
                                       ms.numpy().astype(dt, copy=False), consts, int(iters), int(H), int(W), int(R), int(probe))
    if log is not None and px.size:
        log.append((torch.from_numpy(px), torch.from_numpy(old), torch.from_numpy(new)))
    return int(n_ch)


def fill_numba(L, P, V, models, sig, jump, prm):
    """:func:`.grg._fill` compiled (CPU tensors; same arguments and result)."""
    import torch

    H, W = L.shape
    f64 = lambda t: t.detach().to(torch.float64).contiguous().numpy()  # noqa: E731
    Lf = L.reshape(-1).clone()
    _fill_kernel(Lf.numpy(), P.reshape(3, -1).contiguous().numpy(), V.reshape(-1).contiguous().numpy(),
                 jump.reshape(-1).to(P.dtype).contiguous().numpy(), sig.reshape(-1).contiguous().numpy(),
                 models.type.contiguous().numpy(), f64(models.n), f64(models.d), f64(models.o), f64(models.r), f64(models.s),
                 float(prm.k_fill * prm.k_px), int(prm.fill_iters), int(H), int(W))
    return Lf.view(H, W)


def bin_moments_numba(lab: np.ndarray, P: np.ndarray, R: int):
    """:func:`.classify._bin_moments` on NumPy arrays (``lab (N,)`` int64 in ``[0, R)``, ``P (3,N)``
    float64) in one compiled pass; returns NumPy ``m0 (R,)``, ``m1 (R,3)``, ``m2 (R,3,3)``."""
    return _bin_moments_kernel(np.ascontiguousarray(lab, dtype=np.int64), np.ascontiguousarray(P, dtype=np.float64), int(R))


def sub_moments_numba(L, P, sub: int, R: int):
    """Moment sums of the labelled pixels of ``L (H,W)`` on every ``sub``-th row and column
    (``P (3,H,W)``, CPU tensors), float64 tensors ``m0 (R,)``, ``m1 (R,3)``, ``m2 (R,3,3)``."""
    import torch

    m0, m1, m2 = _sub_moments_kernel(L.contiguous().numpy(), P.contiguous().numpy(), int(sub), int(R))
    return torch.from_numpy(m0), torch.from_numpy(m1), torch.from_numpy(m2)


def carve_sides_numba(Ls, Ps, sg, take, n, d, k_rms: float):
    """:func:`_carve_sides_kernel` on CPU tensors ``Ls (Hs,Ws)``, ``Ps (3,Hs,Ws)``, ``sg (Hs,Ws)``,
    ``take (R,)``, ``n (R,3)``, ``d (R,)`` (both cast to the points' dtype); NumPy ``(2,Hs,Ws)``."""
    dt = Ps.dtype
    Pn = Ps.contiguous().numpy()
    c = np.array([k_rms, 0.2, 1e-24], dtype=Pn.dtype)
    return _carve_sides_kernel(Ls.contiguous().numpy(), Pn, sg.to(dt).contiguous().numpy(), take.contiguous().numpy(),
                               n.to(dt).contiguous().numpy(), d.to(dt).contiguous().numpy(), c[0], c[1], c[2])


def pixel_borders_numba(Lc, models, Pp, Vp, sig_pad, c: int, k_px: float):
    """:func:`.grg._pixel_borders` compiled (CPU tensors); returns ``(Hp,Wp)`` int64."""
    import torch

    dt = Pp.dtype
    sg = sig_pad.contiguous().numpy() if torch.is_tensor(sig_pad) else np.asarray(sig_pad)
    nd = lambda t: t.to(dt).contiguous().numpy()  # noqa: E731
    cs = np.array([0.2, 1e-12], dtype=Pp.contiguous().numpy().dtype)
    out = _pixel_borders_kernel(Lc.contiguous().numpy(), Pp.contiguous().numpy(), Vp.contiguous().numpy(), sg, int(c),
                                models.type.contiguous().numpy(), nd(models.n), nd(models.d), nd(models.o), nd(models.r), nd(models.s),
                                np.array([k_px], dtype=sg.dtype)[0], cs[0], cs[1])
    return torch.from_numpy(out)


def hue_histograms_numba(key: np.ndarray, hsv: np.ndarray, S: int, n_bins: int):
    """:func:`_hue_histograms_kernel` (NumPy in and out)."""
    return _hue_histograms_kernel(np.ascontiguousarray(key), np.ascontiguousarray(hsv), int(S), int(n_bins))


def label_index_numba(key: np.ndarray, S: int, W: int):
    """:func:`_label_index_kernel` (NumPy in and out): ``order``, ``offsets (S+1,)``, ``boxes (S,4)``."""
    return _label_index_kernel(np.ascontiguousarray(key), int(S), int(W))


def component_inliers_numba(cid, pts, sel, sigf, pn, pd, planar, rms, k_px: float):
    """:func:`_component_inliers_kernel` on CPU tensors; returns the ``(M,)`` bool tensor."""
    import torch

    f = lambda t: np.ascontiguousarray(t.numpy())  # noqa: E731
    return torch.from_numpy(_component_inliers_kernel(f(cid), f(pts), f(sel), f(sigf), f(pn), f(pd), f(planar), f(rms), float(k_px)))


def plane_outliers(X: np.ndarray, noise, lo: np.ndarray, hi: np.ndarray, n: np.ndarray, d: np.ndarray, rms: np.ndarray,
                   k: float) -> np.ndarray:
    """:func:`_plane_outliers_kernel` on NumPy arrays (compiled with numba, else the same test as
    NumPy array operations); ``noise``: a :class:`.cells.NoiseModel` (evaluated in the kernel) or
    any callable ``sigma(z)`` on tensors. Returns the ``(M,)`` bool mask of the points far off
    their segment's plane."""
    import torch

    f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    lo, hi = np.ascontiguousarray(lo, dtype=np.int64), np.ascontiguousarray(hi, dtype=np.int64)
    model = all(hasattr(noise, a) for a in ("zk", "nuk", "sigma_a", "sigma_0"))
    sg = np.zeros(0, np.float64) if model else noise(torch.from_numpy(np.ascontiguousarray(X[2])).clamp_min(1e-6)).double().numpy()
    if _njit is not None:
        zk, nuk = (f64(noise.zk.cpu().numpy()), f64(noise.nuk.cpu().numpy())) if model else (np.zeros(1), np.ones(1))
        sa, s0 = (float(noise.sigma_a), float(noise.sigma_0)) if model else (0.0, 0.0)
        return _plane_outliers_kernel(np.ascontiguousarray(X), sg, zk, nuk, sa, s0, lo, hi, f64(n), f64(d), f64(rms),
                                      float(k), 0.2, 1e-24).view(bool)
    if model:
        sg = noise(torch.from_numpy(np.ascontiguousarray(X[2])).clamp_min(1e-6)).double().numpy()
    out = np.zeros(X.shape[1], bool)
    for j in range(lo.size):
        p = X[:, lo[j]:hi[j]].astype(np.float64)
        dot = n[j] @ p
        ci = np.maximum(np.abs(dot) / np.sqrt(np.maximum((p * p).sum(0), 1e-24)), 0.2)
        out[lo[j]:hi[j]] = np.abs(dot + d[j]) > k * np.maximum(sg[lo[j]:hi[j]] * ci, rms[j])
    return out
