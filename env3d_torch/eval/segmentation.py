"""Range-image segmentation comparison of Hoover et al. (PAMI 1996), as used on SegComp ABW.

Each ground-truth (GT) region and machine-segmented (MS) region is put into one class at overlap
tolerance ``T`` (``0.5 < T <= 1``), with ``O_mn`` the number of pixels shared by GT region ``m``
(``|m|`` pixels) and MS region ``n`` (``|n|`` pixels), counted on the pixels of GT regions only:

* correct detection: ``O_mn >= T |m|`` and ``O_mn >= T |n|``;
* over-segmentation of ``m`` into ``n_1..n_k`` (``k >= 2``): every ``O_mn_i >= T |n_i|`` and
  ``sum_i O_mn_i >= T |m|``;
* under-segmentation of ``m_1..m_k`` into ``n`` (``k >= 2``): every ``O_m_i n >= T |m_i|`` and
  ``sum_i O_m_i n >= T |n|``;
* missed: GT regions in none of these; noise: MS regions in none of these.

Regions already classified are not used again, in the order correct, over, under. For ``T > 0.5``
every condition has at most one partner per region, so the classification is a set of independent
matrix tests (vectorised here) and agrees with the sequential protocol of ``checks/common.py``.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from ._arrays import int_array

__all__ = ["overlap_matrix", "hoover_compare", "hoover_sweep", "hoover_angle_error", "region_adjacency", "HOOVER_KEYS"]

HOOVER_KEYS = ("gt_regions", "seg_regions", "correct", "over", "under", "missed", "noise")


def _labels(x: Any, name: str) -> np.ndarray:
    return int_array(x, name, "integer labels")


def overlap_matrix(gt: Any, seg: Any, ignore_below: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Overlap counts of one image.

    Args:
        gt: ``(H, W)`` GT labels; labels ``< ignore_below`` are not regions and their pixels are
            ignored (ABW: 0 = no data, 1 / 2 = unlabelled, regions from 10).
        seg: ``(H, W)`` segment ids, ``< 0`` = no segment.

    Returns:
        ``(O (M, N) int64, gt_sizes (M,), seg_sizes (N,), gt_ids (M,), seg_ids (N,))``; sizes count
        pixels inside GT regions only.
    """
    g = _labels(gt, "gt")
    s = _labels(seg, "seg")
    if g.shape != s.shape:
        raise ValueError(f"gt and seg must have the same shape, got {g.shape} and {s.shape}")
    keep = g >= ignore_below
    g, s = g[keep], s[keep]
    gids, gi = np.unique(g, return_inverse=True)
    vs = s >= 0
    sids, si = np.unique(s[vs], return_inverse=True)
    M, N = len(gids), len(sids)
    O = np.bincount(gi[vs] * N + si, minlength=M * N).reshape(M, N) if M and N else np.zeros((M, N), np.int64)
    return O.astype(np.int64), np.bincount(gi, minlength=M), O.sum(0), gids, sids


def _classify(O: np.ndarray, gs: np.ndarray, ss: np.ndarray, T: float, return_pairs: bool = False) -> dict:
    M, N = O.shape
    gT = T * gs
    sT = T * ss
    pos = O > 0
    row_ok = pos & (O >= gT[:, None])       # O_mn >= T |m|
    col_ok = pos & (O >= sT[None, :])       # O_mn >= T |n|
    C = row_ok & col_ok
    used_g = C.any(1)
    used_s = C.any(0)
    correct = int(C.sum())
    # over-segmentation: GT m split into >= 2 unused MS regions that each lie (>= T) inside m
    A = col_ok & ~used_g[:, None] & ~used_s[None, :]
    over_m = (A.sum(1) >= 2) & ((O * A).sum(1) >= gT)
    used_g = used_g | over_m
    used_s = used_s | A[over_m].any(0)
    # under-segmentation: MS n covering >= 2 unused GT regions that each lie (>= T) inside n
    B = row_ok & ~used_g[:, None] & ~used_s[None, :]
    under_n = (B.sum(0) >= 2) & ((O * B).sum(0) >= sT)
    used_s = used_s | under_n
    used_g = used_g | B[:, under_n].any(1)
    out = dict(gt_regions=M, seg_regions=N, correct=correct, over=int(over_m.sum()), under=int(under_n.sum()),
               missed=int((~used_g).sum()), noise=int((~used_s).sum()))
    if return_pairs:
        out["correct_pairs"] = np.argwhere(C)  # (correct, 2) indices into gt_ids / seg_ids
    return out


def _check_T(T: float) -> float:
    T = float(T)
    if not (0.5 < T <= 1.0):
        raise ValueError(f"T must be in (0.5, 1] (Hoover et al.'s tolerance), got {T}")
    return T


def _images(gt: Any, seg: Any) -> tuple[list, list, bool]:
    if isinstance(gt, (list, tuple)) or isinstance(seg, (list, tuple)):
        if not isinstance(gt, (list, tuple)) or not isinstance(seg, (list, tuple)) or len(gt) != len(seg):
            raise ValueError("gt and seg lists must have the same length")
        return list(gt), list(seg), True
    g = _labels(gt, "gt")
    s = _labels(seg, "seg")
    if g.shape != s.shape:
        raise ValueError(f"gt and seg must have the same shape, got {g.shape} and {s.shape}")
    if g.ndim == 2:
        return [g], [s], False
    if g.ndim == 3:
        return list(g), list(s), True
    raise ValueError(f"gt must have shape (H, W) or (B, H, W), got {g.shape}")


def _finish(d: dict) -> dict:
    d["correct_rate"] = d["correct"] / d["gt_regions"] if d["gt_regions"] else 0.0
    return d


def hoover_compare(gt: Any, seg: Any, T: float = 0.8, ignore_below: int = 10) -> dict:
    """Hoover et al. comparison of machine segmentation ``seg`` against ``gt`` at tolerance ``T``.

    Args:
        gt: ``(H, W)`` or ``(B, H, W)`` (or a list of images) GT labels, NumPy or torch; labels
            ``< ignore_below`` are not regions (ABW ``.gt-seg``: 0, 1, 2) and their pixels are ignored.
            For labels in the library convention (``-1`` = none, ids ``>= 0``) pass ``ignore_below=0``.
        seg: same shape, segment ids (``< 0`` = no segment).
        T: overlap tolerance, ``0.5 < T <= 1`` (usually 0.8).
        ignore_below: smallest GT label that is a region.

    Returns:
        dict of counts ``gt_regions, seg_regions, correct, over, under, missed, noise`` and
        ``correct_rate = correct / gt_regions`` (0 without GT regions). For a batch the counts are summed
        and ``per_image`` lists the per-image dicts.

    Raises:
        ValueError: shapes differ or ``T`` is outside ``(0.5, 1]``.  TypeError: non-integer labels.
    """
    T = _check_T(T)
    gl, sl, batched = _images(gt, seg)
    per = [_finish(_classify(*overlap_matrix(g, s, ignore_below)[:3], T)) for g, s in zip(gl, sl)]
    if not batched:
        return per[0]
    tot = {k: sum(p[k] for p in per) for k in HOOVER_KEYS}
    tot = _finish(tot)
    tot["per_image"] = per
    return tot


def hoover_sweep(gt: Any, seg: Any, T: Sequence[float] | np.ndarray = (0.51, 0.6, 0.7, 0.8, 0.9, 0.95),
                 ignore_below: int = 10) -> dict:
    """Hoover counts over a range of tolerances (SegComp plots them against ``T``).

    The overlap matrices are computed once per image. ``gt``/``seg`` as in :func:`hoover_compare`
    (one image, a batch or lists; counts are summed over images). Returns a dict with ``T (K,)`` and one
    ``(K,)`` int array per count (float array for ``correct_rate``).
    """
    Ts = [_check_T(t) for t in np.atleast_1d(np.asarray(T, dtype=np.float64))]
    gl, sl, _ = _images(gt, seg)
    mats = [overlap_matrix(g, s, ignore_below)[:3] for g, s in zip(gl, sl)]
    out = {k: np.zeros(len(Ts), np.int64) for k in HOOVER_KEYS}
    for a, t in enumerate(Ts):
        for m in mats:
            c = _classify(*m, t)
            for k in HOOVER_KEYS:
                out[k][a] += c[k]
    out["correct_rate"] = np.where(out["gt_regions"] > 0, out["correct"] / np.maximum(out["gt_regions"], 1), 0.0)
    out["T"] = np.asarray(Ts)
    return out


def region_adjacency(labels: Any, ignore_below: int = 10, radius: int = 3) -> np.ndarray:
    """Pairs of regions closer than ``radius`` pixels (Chebyshev) in a ``(H, W)`` label image.

    ABW ground truth separates regions by a thin band of edge labels, hence the radius. Labels
    ``< ignore_below`` are not regions. Returns ``(P, 2)`` int64 label pairs ``(a, b)`` with ``a < b``.
    """
    L = _labels(labels, "labels")
    if L.ndim != 2:
        raise ValueError(f"labels must have shape (H, W), got {L.shape}")
    H, W = L.shape
    r = int(radius)
    if r < 1:
        raise ValueError(f"radius must be >= 1 pixel, got {radius}")
    P = np.full((H + 2 * r, W + 2 * r), ignore_below - 1, np.int64)
    P[r:r + H, r:r + W] = L
    pairs = []
    for dy in range(0, r + 1):  # half of the window suffices (pairs are symmetric)
        for dx in range(-r, r + 1):
            if dy == 0 and dx <= 0:
                continue
            A = L
            B = P[r + dy:r + dy + H, r + dx:r + dx + W]
            m = (A >= ignore_below) & (B >= ignore_below) & (A != B)
            if m.any():
                a, b = A[m], B[m]
                pairs.append(np.stack([np.minimum(a, b), np.maximum(a, b)], 1))
    if not pairs:
        return np.zeros((0, 2), np.int64)
    return np.unique(np.concatenate(pairs), axis=0)


def _plane_normals(points: np.ndarray, labels: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Least-squares plane normal ``(len(ids), 3)`` of the points of every label id (batched PCA)."""
    idx = np.searchsorted(ids, labels)
    ok = (idx < len(ids)) & (ids[np.minimum(idx, len(ids) - 1)] == labels)
    k, X = idx[ok], points[ok]
    n = np.bincount(k, minlength=len(ids)).astype(np.float64)
    S1 = np.stack([np.bincount(k, X[:, a], len(ids)) for a in range(3)], 1)
    S2 = np.stack([np.stack([np.bincount(k, X[:, a] * X[:, b], len(ids)) for b in range(3)], 1) for a in range(3)], 1)
    nn = np.maximum(n, 1)[:, None, None]
    mu = S1 / nn[:, :, 0]
    cov = S2 / nn - mu[:, :, None] * mu[:, None, :]
    w, V = np.linalg.eigh(cov)
    return V[:, :, 0]


def hoover_angle_error(points: Any, gt: Any, seg: Any, T: float = 0.8, ignore_below: int = 10, radius: int = 3) -> dict:
    """Hoover et al.'s angle measure: for every pair of adjacent GT regions that are both correctly
    detected at tolerance ``T``, the absolute difference between the angle of the two GT planes and the
    angle of the two matching segment planes (planes fitted by least squares to the pixels' points).

    Args:
        points: ``(3, H, W)`` or ``(H, W, 3)`` camera-frame points (m), e.g. ``unproject(frames)[0]``.
        gt, seg: ``(H, W)`` labels as in :func:`hoover_compare`.
        radius: GT regions closer than this many pixels are adjacent (ABW has edge bands between them).

    Returns:
        dict ``mean_deg``, ``std_deg``, ``max_deg``, ``pairs`` (0 and zeros when no pair qualifies).
    """
    T = _check_T(T)
    P = points.detach().cpu().numpy() if isinstance(points, torch.Tensor) else np.asarray(points)
    if P.ndim == 3 and P.shape[0] == 3 and P.shape[-1] != 3:
        P = np.moveaxis(P, 0, -1)
    g = _labels(gt, "gt")
    s = _labels(seg, "seg")
    if P.shape != (*g.shape, 3) or g.shape != s.shape:
        raise ValueError(f"points must be (3, H, W) or (H, W, 3) and gt, seg (H, W) of one size; got {P.shape}, {g.shape}, {s.shape}")
    P = P.astype(np.float64)
    O, gs, ss, gids, sids = overlap_matrix(g, s, ignore_below)
    c = _classify(O, gs, ss, T, return_pairs=True)["correct_pairs"]
    zero = dict(mean_deg=0.0, std_deg=0.0, max_deg=0.0, pairs=0)
    if len(c) < 2:
        return zero
    match = {int(gids[m]): int(sids[n]) for m, n in c}
    adj = region_adjacency(g, ignore_below, radius)
    adj = adj[np.array([a in match and b in match for a, b in adj.tolist()], bool)] if len(adj) else adj
    if len(adj) == 0:
        return zero
    valid = np.isfinite(P).all(-1) & (P[..., 2] > 0)
    keep_g = valid & (g >= ignore_below)
    ng = _plane_normals(P[keep_g], g[keep_g], gids)
    keep_s = valid & (s >= 0) & (g >= ignore_below)
    ns = _plane_normals(P[keep_s], s[keep_s], sids)
    gi = np.searchsorted(gids, adj)
    si = np.searchsorted(sids, np.vectorize(match.get)(adj))

    def angle(N, ij):
        cosv = np.abs((N[ij[:, 0]] * N[ij[:, 1]]).sum(1)).clip(0, 1)  # planes: normal sign is arbitrary
        return np.degrees(np.arccos(cosv))

    d = np.abs(angle(ng, gi) - angle(ns, si))
    return dict(mean_deg=float(d.mean()), std_deg=float(d.std()), max_deg=float(d.max()), pairs=int(len(d)))
