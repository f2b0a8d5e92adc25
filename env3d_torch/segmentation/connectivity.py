"""Segments as connected regions: split a label image's segments into their 4-connected pieces.

Region growing (Algorithm 9) yields connected regions, and the range-segmentation protocol
(Hoover et al.) counts connected regions. The parallel stages can leave a segment in several
pieces: the final merge joins coplanar segments across one-pixel gaps, and one plane seen on both
sides of an occluder is one model. :func:`split_disconnected` gives every piece of at least the
segment's minimum size a label of its own; smaller pieces stay with the segment's largest piece.
With a :class:`PlaneBridge`, two pieces of one plane segment stay together where the plane itself
continues across a gap of a few pixels between them and one plane fits both: a face seen past the
end of an occluder in front of it (a cupboard's side panel past its shelves), a one-pixel gap of
unlabelled pixels. A face a step behind the gap or at an angle to the plane does not join them.

On the CPU with numba the components come from a compiled two-pass labelling (provisional ids in
raster order joined by a union-find; twice as fast as OpenCV here). Without numba they are
OpenCV's (``cv2.connectedComponents``) on a grid of twice the resolution: the even nodes are the
labelled pixels, the odd nodes between two of them are set when both carry the same label, so a
4-connected component of that grid is a 4-connected set of pixels of one label. Both number the
components in the raster order of their first pixels (tested equal).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .._checks import check_shape
from . import rings as _rk
from .rings import _add_point, _symmetrize, _uf_root

__all__ = ["PlaneBridge", "same_label_components", "split_disconnected"]


def _relabel_kernel(comp, new_of, H, W):
    """``new_of`` of the components ``comp (H,W)``: the ``(H,W)`` int64 label image."""
    out = np.empty((H, W), np.int64)
    for y in range(H):
        for x in range(W):
            out[y, x] = new_of[comp[y, x]]
    return out


def _uf_pieces_kernel(L):
    """The components of :func:`_pieces` by a two-pass labelling (4-neighbours of one label):
    provisional ids in raster order, joined in a union-find whose roots are the smallest ids, then
    numbered by root. Returns ``(n, comp (H,W) int32 ids 1..n-1 in the raster order of their first
    pixels, 0 unlabelled; lab (n,), size (n,))``: OpenCV's numbering of the doubled grid."""
    H, W = L.shape
    prov = np.zeros((H, W), np.int32)
    parent = np.zeros(H * W // 2 + 2, np.int32)
    m = 1
    for y in range(H):
        for x in range(W):
            a = L[y, x]
            if a < 0:
                continue
            left = prov[y, x - 1] if (x > 0 and L[y, x - 1] == a) else 0
            up = prov[y - 1, x] if (y > 0 and L[y - 1, x] == a) else 0
            if left == 0 and up == 0:
                if m >= parent.size:  # (a checkerboard of labels needs more provisional ids)
                    grown = np.zeros(2 * parent.size, np.int32)
                    grown[:parent.size] = parent
                    parent = grown
                parent[m] = m
                prov[y, x] = m
                m += 1
            elif up == 0:
                prov[y, x] = left
            elif left == 0 or left == up:
                prov[y, x] = up
            else:
                ra = _uf_root(parent, left)
                rb = _uf_root(parent, up)
                if ra < rb:
                    parent[rb] = ra
                elif rb < ra:
                    parent[ra] = rb
                prov[y, x] = left
    final = np.zeros(m, np.int32)
    n = 1
    for q in range(1, m):  # roots are the smallest ids of their sets: ascending order resolves all
        r = _uf_root(parent, q)
        if r == q:
            final[q] = n
            n += 1
        else:
            final[q] = final[r]
    comp = np.zeros((H, W), np.int32)
    lab = np.full(n, -1, np.int64)
    size = np.zeros(n, np.int64)
    for y in range(H):
        for x in range(W):
            q = prov[y, x]
            if q > 0:
                c = final[q]
                comp[y, x] = c
                lab[c] = L[y, x]
                size[c] += 1
    return n, comp, lab, size


def _pieces(labels: np.ndarray):
    """``(n, comp, lab, size)``: the 4-connected same-label components, ``comp (H,W)`` int32 ids
    ``1..n-1`` in the raster order of their first pixels (0 unlabelled), every component's label
    and pixel count (``lab[0] = -1``). Compiled two-pass labelling on the CPU with numba, else
    OpenCV on a grid of twice the resolution (module doc; the same numbering)."""
    import cv2

    if _rk.available():
        return _uf_pieces_kernel(labels)
    H, W = labels.shape
    g = np.zeros((2 * H - 1, 2 * W - 1), np.uint8)
    v = labels >= 0
    g[0::2, 0::2] = v
    g[0::2, 1::2] = v[:, :-1] & (labels[:, :-1] == labels[:, 1:])
    g[1::2, 0::2] = v[:-1] & (labels[:-1] == labels[1:])
    # 8-connectivity gives the same components on this grid (two diagonal grid neighbours are two
    # links that share a pixel, or a pixel and an always-empty odd-odd node) and OpenCV's 8-connected
    # labelling is the faster one
    n, cc = cv2.connectedComponents(g, connectivity=8, ltype=cv2.CV_32S)
    c = np.ascontiguousarray(cc[0::2, 0::2])
    lab = np.full(n, -1, np.int64)
    lab[c[v]] = labels[v]
    size = np.bincount(c[v], minlength=n)
    return int(n), c, lab, size


def same_label_components(labels: np.ndarray) -> tuple[int, np.ndarray]:
    """4-connected components of the pixels of equal label.

    Args:
        labels: ``(H,W)`` integer array, ``< 0`` = no segment.
    Returns:
        ``(n, comp)``: ``comp (H,W)`` int32 component ids ``1..n-1`` (0 where unlabelled); the
        pixels of one component share one label.
    """
    labels = np.ascontiguousarray(labels, dtype=np.int64)
    n, comp, _, _ = _pieces(labels)
    return int(n), comp


@dataclass
class PlaneBridge:
    """What :func:`split_disconnected` needs to keep the pieces of one plane segment together where
    the plane continues across a narrow gap (:func:`_bridged_groups`). ``S`` segments of the label
    image, ``(H,W)`` its size.

    Attributes:
        points: ``(3,H,W)`` NumPy camera-frame points (m). valid: ``(H,W)`` bool.
        sigma: ``(H,W)`` depth noise bound per pixel (m).
        models: the segments' model table on the CPU, row ``i`` for label ``i``
            (:meth:`.grg._Models.rows`): ``type``, ``n``, ``d``, ``o``, ``r`` (the residuals of
            :func:`.grg._model_residual`) and ``s``, the model RMS (m). Only plane segments are
            joined.
        k: noise units of the on-plane test (``k_px``); gap: px, how far a gap pixel may lie from
            each of the two pieces (``bridge_gap``); rms_ratio: the coplanarity test's bound
            (``bridge_rms``).
    """

    points: np.ndarray
    valid: np.ndarray
    sigma: np.ndarray
    models: Any
    k: float
    gap: int
    rms_ratio: float


def _piece_stats_kernel(cc, lut, P, k):
    """One pass over the image: for the components with ``lut[c] >= 0`` their bounding box
    ``(k,4)`` int64 (rows ``y0..y1``, columns ``x0..x1``, inclusive) and the count, sums ``(k,3)``
    and raw second moments ``(k,3,3)`` of their points ``P (3,H,W)`` in float64
    (:func:`.rings._add_point`)."""
    H, W = cc.shape
    box = np.empty((k, 4), np.int64)
    box[:, 0] = H
    box[:, 1] = -1
    box[:, 2] = W
    box[:, 3] = -1
    m0 = np.zeros(k)
    m1 = np.zeros((k, 3))
    m2 = np.zeros((k, 3, 3))
    for y in range(H):
        for x in range(W):
            i = lut[cc[y, x]]
            if i < 0:
                continue
            box[i, 0] = min(box[i, 0], y)
            box[i, 1] = max(box[i, 1], y)
            box[i, 2] = min(box[i, 2], x)
            box[i, 3] = max(box[i, 3], x)
            _add_point(m0, m1, m2, i, np.float64(P[0, y, x]), np.float64(P[1, y, x]), np.float64(P[2, y, x]))
    _symmetrize(m2)
    return box, m0, m1, m2


def _piece_stats(cc: np.ndarray, pieces: np.ndarray, n: int, P: np.ndarray):
    """Bounding boxes ``(k,4)`` (``y0, y1, x0, x1`` inclusive), point counts ``(k,)``, sums
    ``(k,3)`` and raw second moments ``(k,3,3)`` (float64) of the components ``pieces`` (ids of
    ``cc``, ``n`` components in all; ``P (3,H,W)`` points), in one pass over the image (compiled
    with numba, else NumPy and :func:`.classify._bin_moments`)."""
    k = pieces.size
    lut = np.full(n, -1, np.int64)
    lut[pieces] = np.arange(k)
    if _rk.available():
        box, m0, m1, m2 = _piece_stats_kernel(cc, lut, np.ascontiguousarray(P), k)
    else:
        from .classify import _bin_moments

        H, W = cc.shape
        sel = lut[cc.reshape(-1)]
        idx = np.flatnonzero(sel >= 0)
        i = sel[idx]
        ys, xs = idx // W, idx % W
        box = np.stack([np.full(k, H), np.full(k, -1), np.full(k, W), np.full(k, -1)], 1)
        np.minimum.at(box[:, 0], i, ys)
        np.maximum.at(box[:, 1], i, ys)
        np.minimum.at(box[:, 2], i, xs)
        np.maximum.at(box[:, 3], i, xs)
        q = torch.from_numpy(np.ascontiguousarray(P.reshape(3, -1)[:, idx], dtype=np.float64))
        m0, m1, m2 = (t.numpy() for t in _bin_moments(torch.from_numpy(i), q, k))
    return box, m0, m1, m2


def _bridged_groups(L: np.ndarray, cc: np.ndarray, segs: np.ndarray, pieces: np.ndarray, boxes: np.ndarray, moments: tuple,
                    bridge: PlaneBridge) -> np.ndarray:
    """Which pieces ``pieces`` (component ids of ``cc``, of the plane segments ``segs``, one entry
    per piece; ``boxes`` and ``moments = (m0, m1, m2)`` their :func:`_piece_stats`) one surface
    joins across a narrow gap. Two pieces of one segment are joined when a 4-connected path of gap
    pixels links them, every gap pixel valid, within ``g = bridge.gap`` px (Chebyshev) of *both*
    pieces and on the segment's plane: ``|n . x + d| <= k max(rms, sigma cos)`` (``k = bridge.k``,
    the noise bound of the fill) and, for a pixel of another segment, within one noise unit of its
    own model's fit (:func:`.grg._model_residual`: the surfaces meet there; a parallel face a step
    behind fits its own plane better by the step). So only gaps up to ``g`` px wide are crossed,
    never a corridor along another surface. The two pieces must also be one plane
    (:func:`_coplanar_pairs` with ``bridge.rms_ratio``). Returns a group id per piece (joined
    pieces share one, the index of one of them)."""
    import cv2

    from .cells import cos_incidence
    from .grg import _model_residual

    g = int(bridge.gap)
    H, W = L.shape
    M = bridge.models
    grp = np.arange(pieces.size)
    box = boxes + np.array([-g, g + 1, -g, g + 1])  # widened by g, end-exclusive
    se = np.ones((2 * g + 1, 2 * g + 1), np.uint8)
    # candidate pairs: two pieces of one segment whose widened boxes overlap (the gap pixels lie
    # within g of both pieces); of those, the coplanar ones (all their plane fits in one call)
    I, J = np.triu_indices(pieces.size, 1)
    lo = np.maximum(box[I], box[J])
    hi = np.minimum(box[I], box[J])
    cand = (segs[I] == segs[J]) & (lo[:, 0] < hi[:, 1]) & (lo[:, 2] < hi[:, 3])
    I, J, lo, hi = I[cand], J[cand], lo[cand], hi[cand]
    if not I.size:
        return grp
    flat = _coplanar_pairs(moments, I, J, bridge.rms_ratio)
    I, J, lo, hi = I[flat], J[flat], lo[flat], hi[flat]
    # every coplanar pair's crop and gap pixels (the overlap of their widened boxes, and the pieces'
    # pixels within g + 1 of it: their dilation, the pixels next to a gap pixel) ...
    crops = []
    for i, j, (gy0, _, gx0, _), (_, gy1, _, gx1) in zip(I.tolist(), J.tolist(), lo.tolist(), hi.tolist()):
        y0, y1, x0, x1 = max(gy0 - g - 1, 0), min(gy1 + g + 1, H), max(gx0 - g - 1, 0), min(gx1 + g + 1, W)
        cs = cc[y0:y1, x0:x1]
        mi, mj = (cs == pieces[i]).view(np.uint8), (cs == pieces[j]).view(np.uint8)
        gap = (cv2.dilate(mi, se) > 0) & (cv2.dilate(mj, se) > 0) & (mi == 0) & (mj == 0) & bridge.valid[y0:y1, x0:x1]
        ys, xs = np.nonzero(gap)
        if ys.size:
            crops.append((i, j, mi, mj, ys, xs, y0 + ys, x0 + xs))
    if not crops:
        return grp
    # ... then the on-plane tests of all gap pixels at once
    gy = np.concatenate([c[6] for c in crops])
    gx = np.concatenate([c[7] for c in crops])
    q = torch.from_numpy(np.ascontiguousarray(bridge.points[:, gy, gx].T, dtype=np.float64))
    own = torch.from_numpy(np.repeat(segs[[c[0] for c in crops]], [c[4].size for c in crops]))
    res = _model_residual(M, own, q)
    sig = torch.from_numpy(bridge.sigma[gy, gx]).to(torch.float64)
    tol = bridge.k * torch.maximum(sig * cos_incidence(M.n[own], q), M.s[own])
    ok = res <= tol
    t = torch.from_numpy(L[gy, gx])
    oth = ok & (t >= 0) & (t != own)
    if bool(oth.any()):  # (a segment without a model fits nothing: residual inf)
        ok[oth] = res[oth] <= _model_residual(M, t[oth], q[oth]) + tol[oth] / bridge.k
    ok = np.split(ok.numpy(), np.cumsum([c[4].size for c in crops])[:-1])
    for (i, j, mi, mj, ys, xs, _, _), okc in zip(crops, ok):
        if grp[i] == grp[j] or not okc.any():
            continue  # joined already, or no gap pixel on the plane
        k = (mi > 0) | (mj > 0)
        k[ys[okc], xs[okc]] = True
        _, comp = cv2.connectedComponents(k.view(np.uint8), connectivity=4)
        hit = np.zeros(int(comp.max()) + 1, bool)
        hit[comp[mi > 0]] = True
        if hit[comp[mj > 0]].any():  # one component holds pixels of both pieces
            grp[grp == grp[j]] = grp[i]
    return grp


def _coplanar_pairs(moments: tuple, I: np.ndarray, J: np.ndarray, ratio: float) -> np.ndarray:
    """For each pair ``(I[p], J[p])`` of pieces (point counts, sums and raw second moments
    ``moments = (m0 (k,), m1 (k,3), m2 (k,3,3))``): are they one plane? The RMS of their joint
    least-squares plane fit is at most ``ratio`` times their pooled RMS, and each piece's RMS about
    the joint plane at most ``ratio`` times the larger of its own fit's RMS and the joint fit's
    (two faces at an angle or a step apart fit one plane worse; a small piece at an angle hardly
    moves the joint fit but lies off it). RMS values below ``_RMS_FLOOR`` count as that
    (noise-free data). All fits in one call of :func:`.grg.plane_from_moments`. Returns
    ``(len(I),)`` bool."""
    from .grg import plane_from_moments

    m0, m1, m2 = moments
    N = np.concatenate([m0[I], m0[J], m0[I] + m0[J]])
    S1 = np.concatenate([m1[I], m1[J], m1[I] + m1[J]])
    S2 = np.concatenate([m2[I], m2[J], m2[I] + m2[J]])
    nrm, d, _, lam = (t.numpy() for t in plane_from_moments(*(torch.from_numpy(np.ascontiguousarray(a)) for a in (N, S1, S2))))
    P = I.size
    ms = lam[:, 0]  # mean squared distance to each fit's plane
    msi, msj, joint = ms[:P], ms[P:2 * P], ms[2 * P:]
    nk, dk = nrm[2 * P:], d[2 * P:]  # the joint planes
    f2, r2 = _RMS_FLOOR ** 2, ratio * ratio
    pooled = (N[:P] * msi + N[P:2 * P] * msj) / N[2 * P:]
    ok = joint <= r2 * np.maximum(pooled, f2)
    for sl, own in ((slice(0, P), msi), (slice(P, 2 * P), msj)):  # each piece's mean squared distance to the joint plane
        n_, s1, s2 = N[sl], S1[sl], S2[sl]
        about = (np.einsum("pa,pab,pb->p", nk, s2, nk) + 2.0 * dk * np.einsum("pa,pa->p", nk, s1)) / n_ + dk * dk
        ok &= about <= r2 * np.maximum(np.maximum(own, joint), f2)
    return ok


_RMS_FLOOR = 1e-4  # m; the smallest pooled RMS of the coplanarity test (well below any depth sensor's noise)


def split_disconnected(labels: Tensor, min_px: Tensor, return_counts: bool = False,
                       bridge: PlaneBridge | None = None):
    """One segment per 4-connected piece.

    Args:
        labels: ``(H,W)`` int64 segment ids ``0..S-1``, ``-1`` none.
        min_px: ``(S,)`` integer minimum piece size per segment (pixels): the largest piece
            and every piece of at least this size become segments; a smaller piece stays with the
            largest piece of its segment (no pixel loses its segment).
    Returns:
        ``(new_labels, parent)``: ``new_labels (H,W)`` int64 with ids ``0..S'-1`` in the order of
        the segments (the pieces of one segment consecutive, largest first), ``parent (S',)``
        int64 the segment every new id came from (a segment without pixels gets none). Where no
        segment is split and every segment has pixels, ``new_labels`` is ``labels`` and
        ``parent`` is ``arange(S)``. ``return_counts``: also the pixel count ``(S',)`` int64 of
        every new id (from the pieces' sizes, no extra pass over the image).
        ``bridge``: optional :class:`PlaneBridge`; two pieces of at least the minimum size of one
        plane segment then stay one segment where the plane continues across a gap of a few
        pixels between them (a face seen past the end of an occluder in front of it, a one-pixel
        gap of unlabelled pixels; :func:`_bridged_groups`). Such a segment is connected through
        the gap's pixels, which keep their labels.
    """
    if not isinstance(labels, Tensor) or labels.dtype != torch.int64:
        raise TypeError(f"labels must be an int64 tensor, got {getattr(labels, 'dtype', type(labels).__name__)}")
    if labels.dim() != 2:
        raise ValueError(f"labels must have shape (H, W), got {tuple(labels.shape)}")
    if not isinstance(min_px, Tensor) or min_px.dtype.is_floating_point or min_px.dtype == torch.bool:
        raise TypeError("min_px must be an integer tensor")
    check_shape(min_px, "min_px", (None,))
    S = int(min_px.shape[0])
    dev = labels.device
    L = labels.detach().cpu().numpy()

    def result(lbl, parent, counts):
        parent = torch.from_numpy(parent).to(dev)
        return (lbl, parent, torch.from_numpy(counts).to(dev)) if return_counts else (lbl, parent)

    if L.size == 0:
        return result(labels, np.arange(S), np.zeros(S, np.int64))
    n, cc, lab, size = _pieces(np.ascontiguousarray(L))
    if int(lab.max()) >= S:
        raise ValueError(f"labels hold ids up to {int(lab.max())}, but min_px has {S} entries")
    comp = np.flatnonzero(lab >= 0)
    comp = comp[np.lexsort((-size[comp], lab[comp]))]  # by segment, then largest first
    seg = lab[comp]
    first = np.ones(comp.size, bool)
    first[1:] = seg[1:] != seg[:-1]  # the largest piece of its segment
    own = first | (size[comp] >= min_px.cpu().numpy()[seg])  # a segment of its own
    # a small piece joins its segment's largest piece (the last "first" before it is that one)
    target = np.maximum.accumulate(np.where(first, np.arange(comp.size), 0))
    if bridge is not None and (own & ~first).any():  # pieces of one plane that one surface joins
        many = np.unique(seg[own & ~first])  # the plane segments with several pieces of their own
        from .grg import PLANE

        many = many[(bridge.models.type[torch.from_numpy(many)] == PLANE).numpy()]
        at = np.flatnonzero(own & np.isin(seg, many))
        if at.size:
            box, m0, m1, m2 = _piece_stats(cc, comp[at], n, bridge.points)
            grp = _bridged_groups(L, cc, seg[at], comp[at], box, (m0, m1, m2), bridge)
            lead = np.full(grp.size, grp.size)
            np.minimum.at(lead, grp, np.arange(grp.size))  # a group's lead: its first (largest) piece
            lead_of = at[lead[grp]]
            own[at] = at == lead_of  # a joined piece goes with its group's largest piece
            target[at] = lead_of
    ids = np.cumsum(own) - 1
    ids = np.where(own, ids, ids[target])
    counts = np.bincount(ids, weights=size[comp], minlength=int(own.sum())).astype(np.int64)
    if int(first.sum()) == S and not (own & ~first).any():  # every segment present, none split: unchanged
        return result(labels, np.arange(S), counts)
    new_of = np.full(n, -1, np.int64)
    new_of[comp] = ids
    H, W = L.shape
    out = _relabel_kernel(cc, new_of, H, W) if _rk.available() else new_of[cc]
    return result(torch.from_numpy(out).to(dev), seg[own], counts)


_rk.jit_all(globals(), ("_relabel_kernel", "_uf_pieces_kernel", "_piece_stats_kernel"))
