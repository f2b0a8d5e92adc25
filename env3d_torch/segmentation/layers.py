"""Layer split: plane segments that hold two faces a step apart (GRG post-stage).

Every test of the earlier stages compares single pixels (or blocks) with a plane in units of
the pixel noise. Two parallel faces a small step apart -- cupboard doors 2 cm before the
carcass, seen at 2.3 m where the Kinect's depth noise is ~8 mm -- lie within that tolerance of
one plane, and the stages join them. Over a whole face the step is nevertheless obvious: the
mean of ``m`` pixels has ``1/sqrt(m)`` of the pixel noise. This stage looks for it in the
*smoothed* residual field of each plane segment:

1. ``p_bar`` = the mean of the points of the same segment in a ``(2r+1)^2`` window (``r =
   layer_radius``), which averages the noise down by ~``2r+1`` and keeps a step sharp;
2. the signed distances ``v = n . p_bar + d`` to the segment's plane are split in two by Otsu's
   threshold (each side at least ``s_min_plane`` pixels);
3. two-plane refinement: planes ``A`` and ``B`` are fitted (PCA) to the raw points of each side,
   every pixel goes to the plane its ``p_bar`` is nearer to, up to ``_ITERS`` rounds (a segment
   whose Otsu sides lie less than ``_PRE k_step`` noise widths apart skips it: with Gaussian noise
   the sides are ~1.6 / 5 = 0.3 widths apart, two faces ``k_step`` widths apart about half a step);
4. the split is kept when the two sides are two surfaces, not the two halves of one noisy or
   slightly bent one:

   * separation ``D = dl / sqrt((s_A^2 + s_B^2) / 2) >= layer_sep``, with ``dl`` the mean
     distance of one side's ``p_bar`` from the other side's plane (the smaller of the two) and
     ``s_A``, ``s_B`` the RMS distances of each side's ``p_bar`` from its own plane. For one
     plane with Gaussian noise, Otsu's split gives ``D ~ 2.65`` whatever the noise level
     (``2 * 0.798 / 0.603``); a wall bowed by 2.5 cm stays below ``layer_sep`` (tests); the segments not
     split on ABW, TUM fr1_rpy, other real Kinect frames and the synthetic presets have 99 %
     quantiles of 3.6-4.4 and maxima of 4.3-5.5 (``scripts/diag_layers.py``);
   * effect size ``dl >= k_step * max(mean(sigma_eff max(cos, 0.2)), rms_A, rms_B)``, with
     ``rms_A``, ``rms_B`` the raw points' RMS about each side's plane: the step in noise widths
     that keeps the final merge from joining parallel faces (:func:`.graph.merge_segments`), so
     a split face is not one the merge would have joined (a 2 cm step at 2.3 m, 2.5 Kinect
     noise widths, is at that limit).

**The parallel candidate.** Two thin faces at right angles -- a table leg 2.5 cm behind its
apron, a 4 cm strip above a 5 cm strip -- defeat step 3: each strip's own plane is free to
tilt about its long axis, the plane extrapolated along the other strip crosses it, and the
nearer-plane test cuts the leg in half. A segment
the free split does not separate (past the prefilter) is tried once more:

a. the faces' common normal from the differences of same-label window means one sample apart
   along rows and columns (tangent to the faces; the differences across the step are dropped by
   a robust 3-sigma rule on their median, three rounds);
b. Otsu's threshold of the window means' distances along that normal (and the prefilter again);
c. the two-plane refinement with *parallel* planes (the pooled within-side scatter's normal, a
   ``d`` per side), the same tests. Table far's legs split (seed 0: ``D`` 7.9, step 22.6 mm). ABW and
   the other real frames gain no split; TUM fr1_rpy two small pieces in the desk clutter
   (``scripts/diag_layers.py``). Only segments of at most ``_PAR_SAMPLES`` samples (16k px) try
   it: ~40 segments of a Kinect frame reach it, and the large ones cost most (TUM frame 0's first
   round of decisions: 15.0 -> 22.9 ms compiled, ``benchmarks/bench_segmentation_kernels.py``).

The far side ``B`` becomes a new plane segment, both sides are refitted from their pixels, and
the two are examined again (``passes`` times in all: a third face). The connectivity step
(:mod:`.connectivity`) then makes separate segments of the pieces (the four doors of one
layer). ``layers=False`` switches the stage off.

Decisions run on every second row and column (a segment with more than ``_MAX_SAMPLES`` such
samples keeps every stride-th; every third row and column loses the far views' layer splits:
planes found 96.3 % instead of 97.1 %, ``docs/results_segmentation_speed.md`` round 16). Along a
row the window means keep their columns' same-label sums, so a shifted window adds only its new
columns; the two-plane refinement moves only the moments of the samples that change sides. The
per-segment work is one compiled pass (numba) on the CPU;
:func:`_decide_torch` is the same computation in torch (other devices, or without numba),
tested against it.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from .._checks import check_shape
from . import rings as _rk
from .fits_jit import _centred_scatter, _plane_fit_into
from .rings import _add_point, _move_point, _sym3, _symmetrize, jit_all

__all__ = ["split_layers", "same_label_box_mean"]

#: rounds of the two-plane refinement (both candidates: fewer rounds leave unconverged splits that
#: pass by chance, e.g. one of ABW image 0 at 4 rounds)
_ITERS = 10


# --------------------------------------------------------------------------------------------
# compiled kernels (numba; :func:`_decide_torch` and :func:`same_label_box_mean` are their torch forms)


def _fit_sides(m0, m1, m2, pa, pb):
    """Planes of the two sides (rows 0 and 1 of the moment sums :func:`.rings._add_point` builds)
    into ``pa`` and ``pb`` (``normal (3)`` towards the camera, ``d``): the fit of
    :func:`.grg.plane_from_moments` (:func:`.fits_jit._plane_fit_into`)."""
    _symmetrize(m2)
    nrm = np.empty(3)
    mu = np.empty(3)
    lam = np.empty(3)
    for c in range(2):
        if m0[c] >= 3:
            out = pa if c == 0 else pb
            out[3] = _plane_fit_into(m0[c], m1[c], m2[c], False, nrm, mu, lam)
            out[0], out[1], out[2] = nrm[0], nrm[1], nrm[2]


def _fit_parallel(m0, m1, m2, pa, pb):
    """Two parallel planes of the two sides (rows 0 and 1 of the moment sums): the normal of the
    pooled within-side scatter (towards the camera), each side's ``d`` through its centroid; into
    ``pa`` and ``pb`` as :func:`_fit_sides`."""
    _symmetrize(m2)
    C = np.zeros((3, 3))
    Cc = np.empty((3, 3))
    mu = np.zeros((2, 3))
    for c in range(2):
        _centred_scatter(m0[c], m1[c], m2[c], mu[c], Cc)  # per point: the sum is m0 times it
        C += max(m0[c], 1e-12) * Cc
    for i in range(3):
        C[i, i] += 1e-18
    lam = np.empty(3)
    nrm = np.empty(3)
    _sym3(C[0, 0], C[0, 1], C[0, 2], C[1, 1], C[1, 2], C[2, 2], lam, nrm)
    if nrm[0] * mu[0, 0] + nrm[1] * mu[0, 1] + nrm[2] * mu[0, 2] > 0:
        nrm[0], nrm[1], nrm[2] = -nrm[0], -nrm[1], -nrm[2]
    for c in range(2):
        out = pa if c == 0 else pb
        out[0], out[1], out[2] = nrm[0], nrm[1], nrm[2]
        out[3] = -(nrm[0] * mu[c, 0] + nrm[1] * mu[c, 1] + nrm[2] * mu[c, 2])


def _fit_two(m0, m1, m2, parallel, pa, pb):
    """:func:`_fit_parallel` with ``parallel``, else :func:`_fit_sides`."""
    if parallel:
        _fit_parallel(m0, m1, m2, pa, pb)
    else:
        _fit_sides(m0, m1, m2, pa, pb)


def _two_planes(Pb, Pr, sc, a, n, inB, n_min, iters, parallel, pa, pb):
    """Two-plane refinement of one segment's samples ``a .. a+n`` from the split ``inB (n,)``
    (updated in place): every round fits the sides' planes (:func:`_fit_sides`, or
    :func:`_fit_parallel` with ``parallel``) and moves every sample to the plane its window mean
    is nearer to (the sides' moment sums are updated by the samples that move, not summed anew).
    Returns ``(ok, D, dl, scale)`` (module doc; ``ok`` false when a side falls below ``n_min``)
    with the final planes in ``pa``, ``pb``."""
    m0 = np.zeros(2)
    m1 = np.zeros((2, 3))
    m2 = np.zeros((2, 3, 3))
    for t in range(n):
        _add_point(m0, m1, m2, 1 if inB[t] else 0, Pr[0, a + t], Pr[1, a + t], Pr[2, a + t])
    for it in range(iters):
        if m0[0] < n_min or m0[1] < n_min:
            return False, 0.0, 0.0, 0.0
        _fit_two(m0, m1, m2, parallel, pa, pb)
        changed = False
        for t in range(n):
            x, y, z = Pb[0, a + t], Pb[1, a + t], Pb[2, a + t]
            nb = abs(pb[0] * x + pb[1] * y + pb[2] * z + pb[3]) < abs(pa[0] * x + pa[1] * y + pa[2] * z + pa[3])
            if nb != inB[t]:  # only a sample that changes sides moves its moments
                inB[t] = nb
                changed = True
                _move_point(m0, m1, m2, 0 if nb else 1, 1 if nb else 0, Pr[0, a + t], Pr[1, a + t], Pr[2, a + t])
        if not changed:
            break
    if m0[0] < n_min or m0[1] < n_min:
        return False, 0.0, 0.0, 0.0
    _fit_two(m0, m1, m2, parallel, pa, pb)
    sA = 0.0
    sB = 0.0
    mAB = 0.0  # mean distance of B's window means from plane A
    mBA = 0.0
    nA = 0
    nB = 0
    scale = 0.0
    rA = 0.0  # raw RMS of each side about its plane
    rB = 0.0
    for t in range(n):
        x, y, z = Pb[0, a + t], Pb[1, a + t], Pb[2, a + t]
        eA = pa[0] * x + pa[1] * y + pa[2] * z + pa[3]
        eB = pb[0] * x + pb[1] * y + pb[2] * z + pb[3]
        if inB[t]:
            sB += eB * eB
            mAB += eA
            nB += 1
        else:
            sA += eA * eA
            mBA += eB
            nA += 1
        scale += sc[a + t]
        x, y, z = Pr[0, a + t], Pr[1, a + t], Pr[2, a + t]
        if inB[t]:
            e = pb[0] * x + pb[1] * y + pb[2] * z + pb[3]
            rB += e * e
        else:
            e = pa[0] * x + pa[1] * y + pa[2] * z + pa[3]
            rA += e * e
    rA = np.sqrt(rA / nA)
    rB = np.sqrt(rB / nB)
    sA = np.sqrt(sA / nA)
    sB = np.sqrt(sB / nB)
    dl = min(abs(mAB / nB), abs(mBA / nA))
    D = dl / max(np.sqrt(0.5 * (sA * sA + sB * sB)), 1e-300)
    scale = max(scale / n, rA, rB)
    return True, D, dl, scale


def _tangent_split(L, P, lab, si, sj, sidx, Pb, a, n, r, sub, n_min, nbins, inB):
    """The parallel candidate's initial split (module doc): the faces' common normal from the
    differences of same-label window means one sample apart along rows and columns (tangent to
    the faces; the differences across a step are dropped by a robust 3-sigma rule, three rounds),
    then Otsu's threshold of the window means' distances along it, into ``inB (n,)``. Returns
    ``(ok, d0)``: false when there are too few differences or no Otsu split; ``d0`` the distance
    of the two sides' means along the normal."""
    H, W = L.shape
    dv = np.empty((3, 2 * n))
    m = 0
    q = np.empty(3)
    for t in range(n):
        i, j = si[a + t], sj[a + t]
        for k in range(2):
            i2 = i + (sub if k == 1 else 0)
            j2 = j + (sub if k == 0 else 0)
            if i2 < H and j2 < W and L[i2, j2] == lab:
                u2 = sidx[(i2 // sub) * ((W + sub - 1) // sub) + j2 // sub]
                if u2 >= 0:  # a sample of the segment: its window mean is there already
                    q[0], q[1], q[2] = Pb[0, u2], Pb[1, u2], Pb[2, u2]
                else:
                    _window_mean(L, P, lab, i2, j2, r, H, W, q)
                dv[0, m] = q[0] - Pb[0, a + t]
                dv[1, m] = q[1] - Pb[1, a + t]
                dv[2, m] = q[2] - Pb[2, a + t]
                m += 1
    if m < 2 * n_min:
        return False, 0.0
    keep = np.ones(m, np.bool_)
    ad = np.empty(m)
    lam = np.empty(3)
    nrm = np.empty(3)
    for _ in range(3):
        c00 = c01 = c02 = c11 = c12 = c22 = 0.0
        for u in range(m):
            if keep[u]:
                x, y, z = dv[0, u], dv[1, u], dv[2, u]
                c00 += x * x
                c01 += x * y
                c02 += x * z
                c11 += y * y
                c12 += y * z
                c22 += z * z
        _sym3(c00, c01, c02, c11, c12, c22, lam, nrm)
        for u in range(m):
            ad[u] = abs(nrm[0] * dv[0, u] + nrm[1] * dv[1, u] + nrm[2] * dv[2, u])
        lim = 3.0 * 1.4826 * np.median(ad[keep])
        for u in range(m):
            keep[u] = ad[u] <= lim
    v = np.empty(n)
    for t in range(n):
        v[t] = nrm[0] * Pb[0, a + t] + nrm[1] * Pb[1, a + t] + nrm[2] * Pb[2, a + t]
    thr = _otsu_hist(v, n_min, nbins)
    if not thr == thr:
        return False, 0.0
    s0 = 0.0
    s1 = 0.0
    n1 = 0
    for t in range(n):
        inB[t] = v[t] > thr
        if inB[t]:
            s1 += v[t]
            n1 += 1
        else:
            s0 += v[t]
    return True, s1 / n1 - s0 / (n - n1)


def _window_mean(L, P, lab, i, j, r, H, W, out):
    """Same-label window mean of ``P (3,H,W)`` at pixel ``(i, j)`` of label ``lab`` into ``out (3,)``."""
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    c = 0
    for ii in range(max(i - r, 0), min(i + r + 1, H)):
        for jj in range(max(j - r, 0), min(j + r + 1, W)):
            if L[ii, jj] == lab:
                s0 += P[0, ii, jj]
                s1 += P[1, ii, jj]
                s2 += P[2, ii, jj]
                c += 1
    out[0], out[1], out[2] = s0 / c, s1 / c, s2 / c


def _window_mean_row(L, P, lab, i, j, r, H, W, cs, tag, out):
    """:func:`_window_mean` for pixels visited along row ``i`` in ascending ``j``: the window's
    column sums of label ``lab`` are kept in ``cs (W,4)`` (sums, count) with ``tag (W,)`` naming
    the label each column was summed for, so a window that shifts along the row sums only its new
    columns. The caller sets ``tag`` to ``-2`` at the start of every row."""
    i0 = max(i - r, 0)
    i1 = min(i + r + 1, H)
    w0 = 0.0
    w1 = 0.0
    w2 = 0.0
    wc = 0.0
    for jj in range(max(j - r, 0), min(j + r + 1, W)):
        if tag[jj] != lab:
            c0 = 0.0
            c1 = 0.0
            c2 = 0.0
            cn = 0.0
            for ii in range(i0, i1):
                if L[ii, jj] == lab:
                    c0 += P[0, ii, jj]
                    c1 += P[1, ii, jj]
                    c2 += P[2, ii, jj]
                    cn += 1.0
            cs[jj, 0], cs[jj, 1], cs[jj, 2], cs[jj, 3] = c0, c1, c2, cn
            tag[jj] = lab
        w0 += cs[jj, 0]
        w1 += cs[jj, 1]
        w2 += cs[jj, 2]
        wc += cs[jj, 3]
    out[0], out[1], out[2] = w0 / wc, w1 / wc, w2 / wc


def _box_kernel(L, P, elig, r):
    """Same-label box mean ``(3,H,W)`` of ``P (3,H,W)`` over ``(2r+1)^2`` windows at the pixels
    of eligible labels (0 elsewhere)."""
    H, W = L.shape
    out = np.zeros((3, H, W))
    q = np.empty(3)
    cs = np.empty((W, 4))
    tag = np.empty(W, np.int64)
    for i in range(H):
        tag[:] = -2
        for j in range(W):
            lab = L[i, j]
            if lab < 0 or not elig[lab]:
                continue
            _window_mean_row(L, P, lab, i, j, r, H, W, cs, tag, q)
            out[0, i, j], out[1, i, j], out[2, i, j] = q[0], q[1], q[2]
    return out


def _otsu_hist(v, n_min, nbins):
    """Otsu's threshold of ``v`` on ``nbins`` equal bins between its extremes, both sides at least
    ``n_min`` values; ``nan`` when no split qualifies. A value goes to the far side when ``> thr``."""
    n = v.size
    lo = v.min()
    hi = v.max()
    if not hi > lo:
        return np.nan
    w = (hi - lo) / nbins
    hc = np.zeros(nbins, np.int64)
    hs = np.zeros(nbins)
    for t in range(n):
        k = int((v[t] - lo) / w)
        if k >= nbins:
            k = nbins - 1
        hc[k] += 1
        hs[k] += v[t]
    tot = 0.0
    for k in range(nbins):
        tot += hs[k]
    best = -1.0
    kb = -1
    na = 0
    c1 = 0.0
    for k in range(nbins - 1):
        na += hc[k]
        c1 += hs[k]
        if na < n_min or n - na < n_min:
            continue
        ma = c1 / na
        mb = (tot - c1) / (n - na)
        bt = na * (n - na) * (ma - mb) * (ma - mb)
        if bt > best:
            best = bt
            kb = k
    if kb < 0:
        return np.nan
    return lo + (kb + 1) * w


def _decide_kernel(L, P, sg, elig, nn, dd, n_min, iters, sep, k_step, r, sub, nbins, pre, max_s, parallel, out_B, stats):
    """The layer test of every eligible segment (module doc) on the pixels of every ``sub``-th row
    and column (``n_min`` counts those; a segment with more than ``max_s`` of them keeps every
    stride-th, ``n_min`` scaled alike), then the far-side pixels of the accepted splits, all
    pixels, into ``out_B (H*W,)``. ``stats (R,5)`` = D, dl, the noise scale (the larger of the
    mean of ``sigma_eff max(cos, 0.2)`` and the two sides' RMS), accepted (1/0), and the parallel
    candidate's D where its refinement ran (else 0). ``L (H,W)``, ``P (3,H,W)``, ``sg (H,W)``."""
    H, W = L.shape
    R = elig.size
    cnt = np.zeros(R + 1, np.int64)
    for i in range(0, H, sub):
        for j in range(0, W, sub):
            lab = L[i, j]
            if lab >= 0 and elig[lab]:
                cnt[lab + 1] += 1
    # a segment with more than max_s samples keeps every stride-th of them (in raster order)
    stride = np.ones(R, np.int64)
    for k in range(R):
        if cnt[k + 1] > max_s:
            stride[k] = (cnt[k + 1] + max_s - 1) // max_s
            cnt[k + 1] = (cnt[k + 1] + stride[k] - 1) // stride[k]
    st = np.cumsum(cnt)
    M = st[R]
    pos = st[:R].copy()
    ordc = np.zeros(R, np.int64)
    Pb = np.empty((3, M))  # window means of the samples, grouped by label
    Pr = np.empty((3, M))  # their raw points
    sc = np.empty(M)  # their noise scale sigma_eff max(cos, 0.2)
    si = np.empty(M, np.int64)  # their pixel
    sj = np.empty(M, np.int64)
    Ws = (W + sub - 1) // sub
    sidx = np.full(((H + sub - 1) // sub) * Ws if parallel else 1, -1, np.int64)  # the sample at a grid node (-1 none)
    q = np.empty(3)
    cs = np.empty((W, 4))
    tag = np.empty(W, np.int64)
    for i in range(0, H, sub):
        tag[:] = -2
        for j in range(0, W, sub):
            lab = L[i, j]
            if lab < 0 or not elig[lab]:
                continue
            o = ordc[lab]
            ordc[lab] += 1
            if o % stride[lab] != 0:
                continue
            t = pos[lab]
            pos[lab] += 1
            _window_mean_row(L, P, lab, i, j, r, H, W, cs, tag, q)
            Pb[0, t], Pb[1, t], Pb[2, t] = q[0], q[1], q[2]
            x, y, z = P[0, i, j], P[1, i, j], P[2, i, j]
            Pr[0, t], Pr[1, t], Pr[2, t] = x, y, z
            si[t], sj[t] = i, j
            if parallel:
                sidx[(i // sub) * Ws + j // sub] = t
            rr = np.sqrt(x * x + y * y + z * z)
            ci = abs(nn[lab, 0] * x + nn[lab, 1] * y + nn[lab, 2] * z) / rr if rr > 0 else 1.0
            sc[t] = sg[i, j] * max(ci, 0.2)
    pa = np.zeros(4)
    pb = np.zeros(4)
    planes = np.zeros((R, 8))
    n_all = n_min
    for k in range(R):
        a, b = st[k], st[k + 1]
        n = b - a
        n_min = max(3, (n_all + stride[k] - 1) // stride[k])  # the minimum side on the kept samples
        if not elig[k] or n < 2 * n_min:
            continue
        v = np.empty(n)
        for t in range(n):
            v[t] = nn[k, 0] * Pb[0, a + t] + nn[k, 1] * Pb[1, a + t] + nn[k, 2] * Pb[2, a + t] + dd[k]
        thr = _otsu_hist(v, n_min, nbins)
        if not thr == thr:
            continue
        inB = v > thr
        # Otsu's split about the segment's own plane: the sides' distance d0 and separation D0.
        # Two faces k_step noise widths apart are >= ~half a step apart here already; a segment
        # whose d0 is below _PRE k_step noise widths (every ordinary plane: ~0.3) is no layer pair
        # and skips the refinement (its stats: D0, d0, the mean noise scale)
        s0 = 0.0
        s1 = 0.0
        q0 = 0.0
        q1 = 0.0
        n1 = 0
        scs = 0.0
        for t in range(n):
            scs += sc[a + t]
            if inB[t]:
                s1 += v[t]
                q1 += v[t] * v[t]
                n1 += 1
            else:
                s0 += v[t]
                q0 += v[t] * v[t]
        n0 = n - n1
        m0 = s0 / n0
        m1 = s1 / n1
        d0 = m1 - m0
        sw = np.sqrt(max((q0 - n0 * m0 * m0 + q1 - n1 * m1 * m1) / n, 0.0))
        if d0 < pre * k_step * scs / n:
            stats[k, 0] = d0 / max(sw, 1e-300)
            stats[k, 1] = d0
            stats[k, 2] = scs / n
            continue
        # refinement from Otsu's split about the segment's plane, free planes (two faces at any angle)
        ok, D, dl, scale = _two_planes(Pb, Pr, sc, a, n, inB, n_min, iters, False, pa, pb)
        if ok:
            stats[k, 0] = D
            stats[k, 1] = dl
            stats[k, 2] = scale
        if ok and D >= sep and dl >= k_step * scale:
            stats[k, 3] = 1.0
            planes[k, :4] = pa
            planes[k, 4:] = pb
            continue
        # the parallel candidate: thin faces (a table leg below its apron) fit free planes badly
        # (each strip's plane tilts about its long axis and the nearer-plane test fails along the
        # other strip), so a segment of at most _PAR_SAMPLES samples that the free split does not
        # separate starts again on the faces' common normal and fits parallel planes (with the
        # first candidate's prefilter: sides less than _PRE k_step noise widths apart along that
        # normal are one face)
        if not parallel or n > _PAR_SAMPLES:
            continue
        ok_t, d0t = _tangent_split(L, P, k, si, sj, sidx, Pb, a, n, r, sub, n_min, nbins, inB)
        if ok_t and d0t >= pre * k_step * scs / n:
            ok2, D2, dl2, scale2 = _two_planes(Pb, Pr, sc, a, n, inB, n_min, iters, True, pa, pb)
            if ok2:
                stats[k, 4] = D2
            if ok2 and D2 >= sep and dl2 >= k_step * scale2:
                stats[k, 0] = D2
                stats[k, 1] = dl2
                stats[k, 2] = scale2
                stats[k, 3] = 1.0
                planes[k, :4] = pa
                planes[k, 4:] = pb
    # every pixel of an accepted segment goes to the plane its window mean is nearer to (no pass
    # when none is accepted, as in most rounds)
    n_acc = 0
    for k in range(R):
        if stats[k, 3] != 0.0:
            n_acc += 1
    for i in range(H if n_acc else 0):
        tag[:] = -2
        for j in range(W):
            lab = L[i, j]
            if lab < 0 or stats[lab, 3] == 0.0:
                continue
            _window_mean_row(L, P, lab, i, j, r, H, W, cs, tag, q)
            e = planes[lab]
            eA = e[0] * q[0] + e[1] * q[1] + e[2] * q[2] + e[3]
            eB = e[4] * q[0] + e[5] * q[1] + e[6] * q[2] + e[7]
            out_B[i * W + j] = abs(eB) < abs(eA)


jit_all(globals(), ("_fit_sides", "_fit_parallel", "_fit_two", "_two_planes", "_tangent_split", "_window_mean", "_window_mean_row", "_box_kernel", "_otsu_hist",
                    "_decide_kernel"))


# --------------------------------------------------------------------------------------------
# torch forms (any device)


def _check_labels(L) -> None:
    if not isinstance(L, Tensor) or L.dtype != torch.int64:
        raise TypeError(f"L must be an int64 tensor, got {getattr(L, 'dtype', type(L).__name__)}")
    if L.dim() != 2:
        raise ValueError(f"L must have shape (H, W), got {tuple(L.shape)}")


def same_label_box_mean(L: Tensor, P: Tensor, elig: Tensor, r: int) -> Tensor:
    """Mean of the points of the same label in the ``(2r+1)^2`` window of every pixel.

    Args:
        L: ``(H,W)`` int64 labels (``-1`` none). P: ``(3,H,W)`` points (m). elig: ``(R,)`` bool,
        the labels to smooth. r: window radius (px).
    Returns:
        ``(3,H,W)`` float64: the means at the pixels of eligible labels, 0 elsewhere.
    """
    _check_labels(L)
    H, W = L.shape
    check_shape(P, "P", (3, H, W))
    check_shape(elig, "elig", (None,))
    if elig.dtype != torch.bool:
        raise TypeError(f"elig must be a bool tensor, got {elig.dtype}")
    if L.numel() and int(L.max()) >= elig.numel():
        raise ValueError(f"L holds labels up to {int(L.max())}, but elig has {elig.numel()} entries")
    if int(r) < 0:
        raise ValueError(f"r must be >= 0, got {r}")
    if L.device.type == "cpu" and _rk.available():
        return torch.from_numpy(_box_kernel(L.contiguous().numpy(), np.ascontiguousarray(P.to(torch.float64).numpy()),
                                            elig.contiguous().numpy(), int(r)))
    Pd = P.to(torch.float64)
    on = (L >= 0) & elig[L.clamp_min(0)]
    s = torch.zeros(3, H, W, dtype=torch.float64, device=L.device)
    c = torch.zeros(H, W, dtype=torch.float64, device=L.device)
    Lp = torch.nn.functional.pad(L[None, None].to(torch.float64), (r, r, r, r), value=-2.0)[0, 0]
    Pp = torch.nn.functional.pad(Pd[None], (r, r, r, r))[0]
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            Ls = Lp[r + dy: r + dy + H, r + dx: r + dx + W]
            m = (Ls == L.to(torch.float64)) & on
            s += Pp[:, r + dy: r + dy + H, r + dx: r + dx + W] * m
            c += m
    return torch.where(on, s / c.clamp_min(1.0), torch.zeros((), dtype=torch.float64, device=L.device))


def _planes_two(Pr: Tensor, g2: Tensor, R2: int) -> tuple[Tensor, Tensor]:
    """Planes ``(R2,4)`` (normal towards the camera, d; :func:`.grg.plane_from_moments`) and
    counts ``(R2,)`` of the points ``Pr (3,M)`` float64 grouped by ``g2 (M,)`` (``-1`` = none)."""
    from .classify import _bin_moments
    from .grg import plane_from_moments

    k = g2 >= 0
    m0, m1, m2 = _bin_moments(g2[k], Pr[:, k].contiguous(), R2)
    n, d, _, _ = plane_from_moments(m0, m1, m2)
    return torch.cat([n, d[:, None]], 1), m0.round().long()


def _planes_parallel(Pr: Tensor, g2: Tensor, R2: int) -> tuple[Tensor, Tensor]:
    """:func:`_fit_parallel` for the pairs of groups ``2k, 2k+1`` of ``g2 (M,)`` (``-1`` none):
    planes ``(R2,4)`` (the pair's pooled normal towards the camera, each group's d) and counts
    ``(R2,)``."""
    from .cells import sym3_eig
    from .classify import _bin_moments

    k = g2 >= 0
    m0, m1, m2 = _bin_moments(g2[k], Pr[:, k].contiguous(), R2)
    mu = m1 / m0.clamp_min(1e-12)[:, None]
    C = (m2 - m0.clamp_min(1e-12)[:, None, None] * mu[:, :, None] * mu[:, None, :]).view(-1, 2, 3, 3).sum(1)
    C = 0.5 * (C + C.transpose(-1, -2)) + 1e-18 * torch.eye(3, dtype=C.dtype, device=C.device)
    nrm = sym3_eig(C)[1]
    nrm = torch.where(((nrm * mu[0::2]).sum(1) > 0)[:, None], -nrm, nrm)
    nr2 = nrm.repeat_interleave(2, 0)
    return torch.cat([nr2, -(nr2 * mu).sum(1, keepdim=True)], 1), m0.round().long()


def _decide_torch(L, P, sg, elig, nn, dd, n_min, iters, sep, k_step, r, sub, nbins, pre, max_s, parallel=True):
    """:func:`_decide_kernel` in torch, all segments at once (any device). Returns ``(out_B (H*W,)
    bool, stats (R,5))``."""
    dev = L.device
    f64 = torch.float64
    H, W = L.shape
    R = elig.numel()
    out_B = torch.zeros(H * W, dtype=torch.bool, device=dev)
    stats = torch.zeros(R, 5, dtype=f64, device=dev)
    Pb_all = same_label_box_mean(L, P, elig, r).reshape(3, -1)
    Lf = L.reshape(-1)
    grid = torch.zeros(H, W, dtype=torch.bool, device=dev)
    grid[::sub, ::sub] = True
    on = grid.reshape(-1) & (Lf >= 0) & elig[Lf.clamp_min(0)]
    sel = torch.nonzero(on).squeeze(1)
    g = Lf[sel]
    cnt = torch.bincount(g, minlength=R)
    stride = torch.where(cnt > max_s, (cnt + max_s - 1) // max_s, torch.ones_like(cnt))  # see _decide_kernel
    srt = torch.sort(g, stable=True)
    start = torch.cumsum(cnt, 0) - cnt
    ordinal = torch.empty_like(g)
    ordinal[srt.indices] = torch.arange(g.numel(), device=dev) - start[srt.values]
    kp = ordinal % stride[g] == 0
    sel, g = sel[kp], g[kp]
    cnt = torch.bincount(g, minlength=R)
    n_min = torch.clamp((n_min + stride - 1) // stride, min=3)  # per segment, on the kept samples
    act = elig & (cnt >= 2 * n_min)
    keep = act[g]
    sel, g = sel[keep], g[keep]
    if sel.numel() == 0:
        return out_B, stats
    Pb = Pb_all[:, sel]
    Pr = P.reshape(3, -1)[:, sel].to(f64)
    rr = torch.linalg.vector_norm(Pr, dim=0)
    ci = torch.where(rr > 0, (nn[g] * Pr.T).sum(1).abs() / torch.where(rr > 0, rr, torch.ones_like(rr)), torch.ones_like(rr))
    sc = sg.reshape(-1)[sel].to(f64) * ci.clamp_min(0.2)
    inf = torch.full((R,), float("inf"), dtype=f64, device=dev)

    def otsu(v, act):
        """Otsu's threshold per segment on nbins equal bins between its extremes (``_otsu_hist``):
        ``(thr (R,), act & a split exists)``."""
        lo = inf.scatter_reduce(0, g, v, "amin")
        hi = (-inf).scatter_reduce(0, g, v, "amax")
        act = act & (hi > lo)
        w = torch.where(act, (hi - lo) / nbins, torch.ones_like(lo))
        kb_ = ((v - lo[g]) / w[g]).long().clamp(0, nbins - 1)
        hc = torch.zeros(R * nbins, dtype=torch.long, device=dev).index_add_(0, g * nbins + kb_, torch.ones_like(kb_)).view(R, nbins)
        hs = torch.zeros(R * nbins, dtype=f64, device=dev).index_add_(0, g * nbins + kb_, v).view(R, nbins)
        na = torch.cumsum(hc, 1)[:, :-1]
        c1 = torch.cumsum(hs, 1)[:, :-1]
        n = cnt[:, None]
        naf = na.to(f64)
        ma = c1 / naf.clamp_min(1)
        mb = (hs.sum(1, keepdim=True) - c1) / (n - naf).clamp_min(1)
        bt = naf * (n - naf) * (ma - mb) ** 2
        okn = (na >= n_min[:, None]) & (n - na >= n_min[:, None])
        bt = torch.where(okn, bt, torch.full_like(bt, -1.0))
        kb = torch.argmax(bt, 1)
        return lo + (kb + 1).to(f64) * w, act & okn.any(1)

    def gsum(x, mask):
        return torch.zeros(R, dtype=f64, device=dev).index_add_(0, g, torch.where(mask, x, torch.zeros_like(x)))

    def two_planes(inB, act, fit, rounds):
        """:func:`_two_planes` for the segments ``act``: ``(ok, D, dl, scale, pa, pb, inB)``."""
        live = act.clone()  # refining
        failed = torch.zeros(R, dtype=torch.bool, device=dev)
        for _ in range(rounds):
            g2 = torch.where(live[g], 2 * g + inB.long(), torch.full_like(g, -1))
            pl, m2 = fit(Pr, g2, 2 * R)
            small = (m2.view(R, 2) < n_min[:, None]).any(1) & live
            failed |= small
            live &= ~small
            pa, pb = pl[0::2], pl[1::2]
            eA = (pa[g, :3] * Pb.T).sum(1) + pa[g, 3]
            eB = (pb[g, :3] * Pb.T).sum(1) + pb[g, 3]
            nb = torch.where(live[g], eB.abs() < eA.abs(), inB)
            changed = torch.zeros(R, dtype=torch.bool, device=dev).index_put_((g,), nb != inB, accumulate=True)
            inB = nb
            live &= changed
            if not bool(live.any()):
                break
        ok = act & ~failed
        g2 = torch.where(ok[g], 2 * g + inB.long(), torch.full_like(g, -1))
        pl, m2 = fit(Pr, g2, 2 * R)
        ok &= (m2.view(R, 2) >= n_min[:, None]).all(1)
        pa, pb = pl[0::2], pl[1::2]
        eA = (pa[g, :3] * Pb.T).sum(1) + pa[g, 3]
        eB = (pb[g, :3] * Pb.T).sum(1) + pb[g, 3]
        rA_ = (pa[g, :3] * Pr.T).sum(1) + pa[g, 3]
        rB_ = (pb[g, :3] * Pr.T).sum(1) + pb[g, 3]
        nA, nB = gsum(torch.ones_like(eA), ~inB).clamp_min(1), gsum(torch.ones_like(eA), inB).clamp_min(1)
        sA, sB = (gsum(eA * eA, ~inB) / nA).sqrt(), (gsum(eB * eB, inB) / nB).sqrt()
        rA, rB = (gsum(rA_ * rA_, ~inB) / nA).sqrt(), (gsum(rB_ * rB_, inB) / nB).sqrt()
        dl = torch.minimum((gsum(eA, inB) / nB).abs(), (gsum(eB, ~inB) / nA).abs())
        D = dl / torch.sqrt(0.5 * (sA * sA + sB * sB)).clamp_min(1e-300)
        scale = torch.maximum(gsum(sc, torch.ones_like(inB)) / cnt.clamp_min(1).to(f64), torch.maximum(rA, rB))
        return ok, D, dl, scale, pa, pb, inB

    v = (nn[g] * Pb.T).sum(1) + dd[g]
    thr, act = otsu(v, act)
    inB = v > thr[g]
    one = torch.ones_like(v)
    n1, n0 = gsum(one, inB), gsum(one, ~inB)
    m1, m0 = gsum(v, inB) / n1.clamp_min(1), gsum(v, ~inB) / n0.clamp_min(1)
    d0 = m1 - m0
    sw = ((gsum(v * v, ~inB) - n0 * m0 * m0 + gsum(v * v, inB) - n1 * m1 * m1) / cnt.clamp_min(1)).clamp_min(0).sqrt()
    scale0 = gsum(sc, torch.ones_like(inB)) / cnt.clamp_min(1).to(f64)
    pre_skip = act & (d0 < pre * k_step * scale0)  # see _decide_kernel
    act &= ~pre_skip
    ok, D, dl, scale, pa, pb, _ = two_planes(inB, act, _planes_two, iters)
    acc = ok & (D >= sep) & (dl >= k_step * scale)
    z = torch.zeros_like(D)
    stats = torch.stack([torch.where(ok, D, torch.where(pre_skip, d0 / sw.clamp_min(1e-300), z)),
                         torch.where(ok, dl, torch.where(pre_skip, d0, z)),
                         torch.where(ok, scale, torch.where(pre_skip, scale0, z)), acc.to(f64), z], 1)
    cand = act & ~acc & (cnt <= _PAR_SAMPLES)
    if parallel and bool(cand.any()):  # the parallel candidate (_tangent_split, then parallel planes)
        from .cells import sym3_eig

        t_of = torch.nonzero(cand[g]).squeeze(1)  # the candidates' samples (index in sel)
        g_c = g[t_of]
        sel_c = sel[t_of]
        dv, gd = [], []
        for dy, dx in ((0, sub), (sub, 0)):  # the kernel's order per sample: right, then down
            rr_, cc_ = sel_c // W + dy, sel_c % W + dx
            okn = (rr_ < H) & (cc_ < W)
            nb_ = torch.where(okn, rr_ * W + cc_, torch.zeros_like(rr_))
            okn &= Lf[nb_] == g_c
            dv.append(Pb_all[:, nb_[okn]] - Pb[:, t_of[okn]])
            gd.append(g_c[okn])
        dv, gd = torch.cat(dv, 1).to(f64), torch.cat(gd)
        md = torch.bincount(gd, minlength=R)
        cand &= md >= 2 * n_min
        keep_d = cand[gd]
        o = torch.stack([dv[0] * dv[0], dv[0] * dv[1], dv[0] * dv[2], dv[1] * dv[1], dv[1] * dv[2], dv[2] * dv[2]], 1)
        st_d = torch.cumsum(md, 0) - md  # each segment's first difference in the segment-sorted order
        for _ in range(3):
            cs = torch.zeros(R, 6, dtype=f64, device=dev).index_add_(0, gd, torch.where(keep_d[:, None], o, torch.zeros_like(o)))
            C = torch.stack([cs[:, [0, 1, 2]], cs[:, [1, 3, 4]], cs[:, [2, 4, 5]]], 1)
            nrm = sym3_eig(C)[1]
            ad = (nrm[gd] * dv.T).sum(1).abs()
            # per-segment median of the kept |n . diff| (numpy's: the mean of the two middle values)
            key = torch.where(keep_d, ad, torch.full_like(ad, float("inf")))
            o1 = torch.argsort(key, stable=True)
            o2 = o1[torch.argsort(gd[o1], stable=True)]
            srt_v = key[o2]
            nk = torch.bincount(gd[keep_d], minlength=R)
            lo_i = (st_d + (nk - 1).clamp_min(0) // 2).clamp(max=max(srt_v.numel() - 1, 0))
            hi_i = (st_d + nk // 2).clamp(max=max(srt_v.numel() - 1, 0))
            med = 0.5 * (srt_v[lo_i] + srt_v[hi_i]) if srt_v.numel() else torch.zeros(R, dtype=f64, device=dev)
            keep_d = cand[gd] & (ad <= (3.0 * 1.4826 * med)[gd])
        v2 = (nrm[g] * Pb.T).sum(1)
        thr2, cand = otsu(v2, cand)
        inB2 = torch.where(cand[g], v2 > thr2[g], inB)
        d0t = gsum(v2, inB2) / gsum(one, inB2).clamp_min(1) - gsum(v2, ~inB2) / gsum(one, ~inB2).clamp_min(1)
        cand &= d0t >= pre * k_step * scale0  # the first candidate's prefilter
        ok2, D2, dl2, sc2, pa2, pb2, _ = two_planes(inB2, cand, _planes_parallel, iters)
        acc2 = ok2 & (D2 >= sep) & (dl2 >= k_step * sc2)
        stats[:, 4] = torch.where(ok2, D2, stats[:, 4])
        if bool(acc2.any()):
            stats[acc2] = torch.stack([D2, dl2, sc2, torch.ones_like(D2), D2], 1)[acc2]
            pa = torch.where(acc2[:, None], pa2, pa)
            pb = torch.where(acc2[:, None], pb2, pb)
            acc |= acc2
    px = torch.nonzero((Lf >= 0) & acc[Lf.clamp_min(0)]).squeeze(1)
    if px.numel():
        q, lab = Pb_all[:, px], Lf[px]
        out_B[px] = ((pb[lab, :3] * q.T).sum(1) + pb[lab, 3]).abs() < ((pa[lab, :3] * q.T).sum(1) + pa[lab, 3]).abs()
    return out_B, stats


#: every sub-th row and column decides (the statistics are over thousands of pixels)
_SUB = 2
#: bins of the Otsu threshold
_NBINS = 256
#: segments whose Otsu sides lie less than this share of k_step noise widths apart skip the refinement
_PRE = 0.25
#: the parallel candidate (module doc) for segments the free two-plane split does not separate
_PARALLEL = True
#: ... with at most this many samples (thin faces; the large segments of a Kinect frame cost most)
_PAR_SAMPLES = 4000
#: samples a segment decides on at most (a larger one keeps every stride-th: its statistics are
#: still over thousands of samples; Otsu's split does not find a side of a few hundred pixels in it)
_MAX_SAMPLES = 8000


def _decide(L, P, sg, elig, nn, dd, n_min, sep, k_step, r):
    """The split decisions of one round: ``(out_B (H*W,) bool, stats (R,5))`` (compiled on the CPU)."""
    n_sub = max(3, -(-int(n_min) // (_SUB * _SUB)))  # the minimum side, counted on the samples
    if L.device.type == "cpu" and _rk.available():
        H, W = L.shape
        out_B = np.zeros(H * W, np.bool_)
        stats = np.zeros((elig.numel(), 5))
        # the points and noise in their own dtype (float32 halves the memory the passes read)
        _decide_kernel(L.contiguous().numpy(), np.ascontiguousarray(P.numpy()), np.ascontiguousarray(sg.numpy()),
                       elig.contiguous().numpy(),
                       np.ascontiguousarray(nn.numpy()), np.ascontiguousarray(dd.numpy()), n_sub, _ITERS,
                       float(sep), float(k_step), int(r), _SUB, _NBINS, _PRE, _MAX_SAMPLES, bool(_PARALLEL), out_B, stats)
        return torch.from_numpy(out_B), torch.from_numpy(stats)
    return _decide_torch(L, P, sg, elig, nn, dd, n_sub, _ITERS, float(sep), float(k_step), int(r), _SUB, _NBINS, _PRE, _MAX_SAMPLES,
                         bool(_PARALLEL))


def split_layers(L: Tensor, P: Tensor, models, sig: Tensor, prm, passes: int = 3, log: list | None = None) -> Tensor:
    """Split plane segments that hold faces a step apart (module doc).

    Args:
        L: ``(H,W)`` int64 labels, every label a row of ``models`` (``-1`` none).
        P: ``(3,H,W)`` points (m); sig: ``(H,W)`` per-pixel depth noise ``sigma_eff`` (m).
        models: the frame's model table (:class:`.grg._Models`); new plane rows are appended and
            the split segments refitted in place.
        prm: thresholds (``s_min_plane``, ``k_step``, ``layer_sep``, ``layer_radius``).
        passes: rounds (each examines the segments split in the round before).
        log: if a list, every round appends its ``stats (R,5)`` (D, dl, noise scale, accepted, the
            parallel candidate's D or 0).
    Returns:
        new labels ``(H,W)``.
    """
    from .grg import PLANE, plane_from_moments
    from .cells import label_sizes, pixels_in
    from .classify import _bin_moments

    _check_labels(L)
    H, W = L.shape
    check_shape(P, "P", (3, H, W))
    check_shape(sig, "sig", (H, W))
    if not P.dtype.is_floating_point:
        raise TypeError(f"P must be a floating-point tensor, got {P.dtype}")
    if L.numel() and int(L.max()) >= len(models):
        raise ValueError(f"L holds labels up to {int(L.max())}, but models has {len(models)} rows")
    dev = L.device
    n_min = int(prm.s_min_plane)
    Pd = P.reshape(3, -1).contiguous()
    sg = sig.reshape(-1).to(P.dtype).contiguous()
    Lf = L.reshape(-1).clone()
    todo = None
    for _ in range(passes):
        R = len(models)
        cnt = label_sizes(Lf, R)
        elig = (models.type == PLANE) & (cnt >= 2 * n_min)
        if todo is not None:
            elig &= todo
        if not bool(elig.any()):
            break
        out_B, stats = _decide(Lf.view(H, W), Pd.view(3, H, W), sg.view(H, W), elig, models.n.to(torch.float64),
                               models.d.to(torch.float64), n_min, float(prm.layer_sep), float(prm.k_step), int(prm.layer_radius))
        if log is not None:
            log.append(stats)
        parents = torch.nonzero(stats[:, 3] > 0).squeeze(1).to(dev)
        if parents.numel() == 0:
            break
        # the far sides become new plane rows R, R+1, ... (in the order of their parents)
        child = torch.full((R,), -1, dtype=torch.long, device=dev)
        child[parents] = torch.arange(R, R + parents.numel(), device=dev)
        mv = torch.nonzero(out_B.to(dev)).squeeze(1)
        Lf[mv] = child[Lf[mv]]
        for f in ("type", "n", "d", "o", "r", "m0", "m1", "m2", "s"):
            t = getattr(models, f)
            setattr(models, f, torch.cat([t, t[parents]]))
        ids = torch.cat([parents, child[parents]])
        R2 = len(models)
        isin = torch.zeros(R2 + 1, dtype=torch.bool, device=dev)
        isin[ids + 1] = True
        sel = pixels_in(isin, Lf + 1)  # (ascending)
        m0, m1, m2 = _bin_moments(Lf[sel], Pd[:, sel].to(torch.float64).contiguous(), R2)
        nrm, d, mu, lam = plane_from_moments(m0[ids], m1[ids], m2[ids])
        for f, v in (("m0", m0[ids]), ("m1", m1[ids]), ("m2", m2[ids]), ("n", nrm), ("d", d), ("o", mu),
                     ("s", lam[:, 0].sqrt())):
            t = getattr(models, f).clone()
            t[ids] = v.to(t.dtype)
            setattr(models, f, t)
        todo = torch.zeros(R2, dtype=torch.bool, device=dev)
        todo[ids] = True
    return Lf.view(H, W)
