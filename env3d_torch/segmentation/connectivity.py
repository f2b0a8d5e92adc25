"""Segments as connected regions: split a label image's segments into their 4-connected pieces.

Region growing (Algorithm 9) yields connected regions, and the range-segmentation protocol
(Hoover et al.) counts connected regions. The parallel stages can leave a segment in several
pieces: the final merge joins coplanar segments across one-pixel gaps, and one plane seen on both
sides of an occluder is one model. :func:`split_disconnected` gives every piece of at least the
segment's minimum size a label of its own; smaller pieces stay with the segment's largest piece.

The components are OpenCV's (``cv2.connectedComponents``) on a grid of twice the resolution: the
even nodes are the labelled pixels, the odd nodes between two of them are set when both carry the
same label, so a 4-connected component of that grid is a 4-connected set of pixels of one label.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from .._checks import check_shape
from . import rings as _rk

__all__ = ["same_label_components", "split_disconnected"]


def _grid_kernel(L, g):
    """The doubled grid of :func:`same_label_components` (``g (2H-1,2W-1)`` uint8, zeroed)."""
    H, W = L.shape
    for y in range(H):
        for x in range(W):
            a = L[y, x]
            if a < 0:
                continue
            g[2 * y, 2 * x] = 1
            if x + 1 < W and L[y, x + 1] == a:
                g[2 * y, 2 * x + 1] = 1
            if y + 1 < H and L[y + 1, x] == a:
                g[2 * y + 1, 2 * x] = 1


def _piece_kernel(L, cc, n):
    """Label and pixel count of every component of the doubled grid ``cc`` (its even nodes)."""
    H, W = L.shape
    lab = np.full(n, -1, np.int64)
    size = np.zeros(n, np.int64)
    for y in range(H):
        for x in range(W):
            a = L[y, x]
            if a >= 0:
                c = cc[2 * y, 2 * x]
                lab[c] = a
                size[c] += 1
    return lab, size


def _relabel_kernel(cc, new_of, H, W):
    """``new_of`` of the even nodes of ``cc``: the ``(H,W)`` int64 label image."""
    out = np.empty((H, W), np.int64)
    for y in range(H):
        for x in range(W):
            out[y, x] = new_of[cc[2 * y, 2 * x]]
    return out


def _pieces(labels: np.ndarray):
    """``(n, cc, lab, size)``: OpenCV's components of the doubled grid, every component's label
    and pixel count (``lab[0] = -1``: the unlabelled pixels and links)."""
    import cv2

    H, W = labels.shape
    g = np.zeros((2 * H - 1, 2 * W - 1), np.uint8)
    if _rk.available():
        _grid_kernel(labels, g)
    else:
        v = labels >= 0
        g[0::2, 0::2] = v
        g[0::2, 1::2] = v[:, :-1] & (labels[:, :-1] == labels[:, 1:])
        g[1::2, 0::2] = v[:-1] & (labels[:-1] == labels[1:])
    # 8-connectivity gives the same components on this grid (two diagonal grid neighbours are two
    # links that share a pixel, or a pixel and an always-empty odd-odd node) and OpenCV's 8-connected
    # labelling is the faster one
    n, cc = cv2.connectedComponents(g, connectivity=8, ltype=cv2.CV_32S)
    if _rk.available():
        lab, size = _piece_kernel(labels, cc, int(n))
    else:
        c = cc[0::2, 0::2]
        v = labels >= 0
        lab = np.full(n, -1, np.int64)
        lab[c[v]] = labels[v]
        size = np.bincount(c[v], minlength=n)
    return int(n), cc, lab, size


def same_label_components(labels: np.ndarray) -> tuple[int, np.ndarray]:
    """4-connected components of the pixels of equal label.

    Args:
        labels: ``(H,W)`` integer array, ``< 0`` = no segment.
    Returns:
        ``(n, comp)``: ``comp (H,W)`` int32 component ids ``1..n-1`` (0 where unlabelled); the
        pixels of one component share one label.
    """
    labels = np.ascontiguousarray(labels, dtype=np.int64)
    n, cc, _, _ = _pieces(labels)
    return n, np.ascontiguousarray(cc[0::2, 0::2])


def split_disconnected(labels: Tensor, min_px: Tensor, return_counts: bool = False):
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
    ids = np.cumsum(own) - 1
    # a small piece joins its segment's largest piece (the last "own" id before it is that one)
    head = np.maximum.accumulate(np.where(first, np.arange(comp.size), 0))
    ids = np.where(own, ids, ids[head])
    counts = np.bincount(ids, weights=size[comp], minlength=int(own.sum())).astype(np.int64)
    if int(first.sum()) == S and not (own & ~first).any():  # every segment present, none split: unchanged
        return result(labels, np.arange(S), counts)
    new_of = np.full(n, -1, np.int64)
    new_of[comp] = ids
    H, W = L.shape
    out = _relabel_kernel(cc, new_of, H, W) if _rk.available() else new_of[cc[0::2, 0::2]]
    return result(torch.from_numpy(out).to(dev), seg[own], counts)


_rk.jit_all(globals(), ("_grid_kernel", "_piece_kernel", "_relabel_kernel"))
