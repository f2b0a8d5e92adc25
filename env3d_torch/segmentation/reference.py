"""Sequential reference of GRG (Algorithm 9), literally: best-first region growing over the
4-neighbourhood with the mean-normal criterion (6.53), a segment graph of border pixel pairs,
refinement by smooth border pairs with normals recomputed from same-segment neighbours only
(6.54-6.55), minimum segment size. Pure Python / NumPy, for small images and tests only: it is
the yardstick the parallel :func:`env3d_torch.segment` is compared against (label agreement)."""
from __future__ import annotations

import heapq
import math

import numpy as np

__all__ = ["grg_reference", "pca_normals"]


def pca_normals(P: np.ndarray, valid: np.ndarray, r: int = 2, z_th: float = 0.05) -> np.ndarray:
    """Per-pixel PCA normals ``(H,W,3)`` over the ``(2r+1)^2`` window (neighbours within ``z_th``
    relative depth), oriented towards the camera; 0 where undefined."""
    H, W, _ = P.shape
    N = np.zeros_like(P)
    for i in range(H):
        for j in range(W):
            if not valid[i, j]:
                continue
            q = P[max(0, i - r): i + r + 1, max(0, j - r): j + r + 1].reshape(-1, 3)
            m = valid[max(0, i - r): i + r + 1, max(0, j - r): j + r + 1].reshape(-1)
            q = q[m]
            q = q[np.abs(q[:, 2] - P[i, j, 2]) <= z_th * P[i, j, 2]]
            if len(q) < 3:
                continue
            w, v = np.linalg.eigh(np.cov((q - q.mean(0)).T))
            n = v[:, 0]
            N[i, j] = -n if n @ P[i, j] > 0 else n
    return N


def _one_sided_normal(P, lab, valid, i, j, seg, r=2):
    H, W, _ = P.shape
    sl = (slice(max(0, i - r), i + r + 1), slice(max(0, j - r), j + r + 1))
    m = valid[sl] & (lab[sl] == seg)
    q = P[sl][m]
    if len(q) < 3:
        return None
    w, v = np.linalg.eigh(np.cov((q - q.mean(0)).T))
    n = v[:, 0]
    return -n if n @ P[i, j] > 0 else n


def grg_reference(P: np.ndarray, valid: np.ndarray, alpha_th: float = 0.611, d_th: float = 0.9,
                  s_th: float = 0.873, s_min: int = 150, normals: np.ndarray | None = None,
                  z_th: float = 0.05) -> np.ndarray:
    """Sequential GRG labels ``(H,W)`` (``-1`` none) of points ``P (H,W,3)``.

    Args:
        alpha_th: rad, mean-normal criterion (6.53); d_th: cosine for a smooth border pair (6.54);
        s_th: share of smooth pairs to merge (6.55); s_min: px; z_th: relative depth jump that
        breaks the 4-neighbourhood.
    """
    H, W, _ = P.shape
    N = pca_normals(P, valid) if normals is None else normals
    ok = valid & (np.linalg.norm(N, axis=-1) > 0.5)
    lab = np.full((H, W), -1, np.int64)
    cos_a = math.cos(alpha_th)
    nxt = 0
    for i0 in range(H):
        for j0 in range(W):
            if lab[i0, j0] >= 0 or not ok[i0, j0]:
                continue
            lab[i0, j0] = nxt
            s = N[i0, j0].copy()
            heap = [(0.0, i0, j0)]
            while heap:
                _, i, j = heapq.heappop(heap)
                mean = s / max(np.linalg.norm(s), 1e-12)
                for di, dj in ((0, 1), (0, -1), (1, 0), (-1, 0)):
                    a, b = i + di, j + dj
                    if not (0 <= a < H and 0 <= b < W) or lab[a, b] >= 0 or not ok[a, b]:
                        continue
                    if abs(P[a, b, 2] - P[i, j, 2]) > z_th * P[i, j, 2]:
                        continue
                    c = float(N[a, b] @ mean)
                    if c > cos_a:
                        lab[a, b] = nxt
                        s += N[a, b]
                        heapq.heappush(heap, (1.0 - c, a, b))  # best first: smallest angle
            nxt += 1
    # refinement to a fixed point
    changed = True
    while changed:
        changed = False
        pairs: dict[tuple[int, int], list] = {}
        for i in range(H):
            for j in range(W):
                for a, b in ((i, j + 1), (i + 1, j)):
                    if a < H and b < W and lab[i, j] >= 0 and lab[a, b] >= 0 and lab[i, j] != lab[a, b]:
                        if abs(P[a, b, 2] - P[i, j, 2]) <= z_th * P[i, j, 2]:
                            key = (min(lab[i, j], lab[a, b]), max(lab[i, j], lab[a, b]))
                            pairs.setdefault(key, []).append((i, j, a, b))
        for (s1, s2), bp in sorted(pairs.items(), key=lambda kv: -len(kv[1])):
            smooth = 0
            for i, j, a, b in bp:
                n1 = _one_sided_normal(P, lab, valid, i, j, lab[i, j])
                n2 = _one_sided_normal(P, lab, valid, a, b, lab[a, b])
                if n1 is not None and n2 is not None and float(n1 @ n2) > d_th:
                    smooth += 1
            if smooth / len(bp) > s_th:
                lab[lab == s2] = s1
                changed = True
                break
    ids, cnt = np.unique(lab[lab >= 0], return_counts=True)
    out = np.full_like(lab, -1)
    k = 0
    for sid, c in zip(ids, cnt):
        if c >= s_min:
            out[lab == sid] = k
            k += 1
    return out
