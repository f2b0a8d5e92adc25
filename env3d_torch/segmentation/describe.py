"""Segment description (6.56-6.59): class, pixel count, centroid, plane ``n, d`` / cylinder axis,
origin, radius, height range, contour polygon with holes, dominant colour (HSV hue histogram)."""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ..types import Segment, SurfaceClass
from .contours import mask_polygons, lift_plane, lift_points

__all__ = ["describe_frame", "dominant_color"]

_CLS = {0: SurfaceClass.PLANE, 1: SurfaceClass.CYLINDER, 5: SurfaceClass.OTHER}


def dominant_color(rgb: Tensor, n_bins: int = 18) -> Tensor:
    """Dominant colour of ``rgb (N,3)`` in ``[0,1]``: the most populated hue bin, the mean
    saturation of that bin, the mean value of all pixels, converted back to RGB ``(3,)``."""
    r, g, b = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    mx, _ = rgb.max(1)
    mn, _ = rgb.min(1)
    c = mx - mn
    safe = torch.where(c > 0, c, torch.ones_like(c))
    h = torch.where(mx == r, ((g - b) / safe) % 6, torch.where(mx == g, (b - r) / safe + 2, (r - g) / safe + 4)) / 6.0
    h = torch.where(c > 0, h, torch.zeros_like(h))
    s = torch.where(mx > 0, c / torch.where(mx > 0, mx, torch.ones_like(mx)), torch.zeros_like(mx))
    v = mx
    bins = (h * n_bins).long().clamp(0, n_bins - 1)
    cnt = torch.bincount(bins, minlength=n_bins)
    k = int(cnt.argmax())
    sel = bins == k
    H = (k + 0.5) / n_bins
    S = s[sel].mean()
    V = v.mean()
    # HSV -> RGB
    i = int(H * 6) % 6
    f = H * 6 - int(H * 6)
    p, q, t = V * (1 - S), V * (1 - f * S), V * (1 - (1 - f) * S)
    out = [(V, t, p), (q, V, p), (p, V, t), (p, q, V), (t, p, V), (V, p, q)][i]
    return torch.stack([torch.as_tensor(x, dtype=rgb.dtype) for x in out])


def _plane_pca3(pts3: Tensor, cen: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Plane ``n . x + d = 0`` by PCA of ``pts3 (3,N)`` with centroid ``cen (3,)``; normal towards
    the camera; returns ``n (3,)``, ``d ()``, eigenvalues ``(3,)`` ascending. Differentiable."""
    D = pts3 - cen[:, None]
    C = D @ D.T / pts3.shape[1]
    lam, vec = torch.linalg.eigh(C)
    n = vec[:, 0]
    n = torch.where((n * cen).sum() > 0, -n, n)
    return n, -(n * cen).sum(), lam


def describe_frame(fs, points: Tensor, K: Tensor, color: Tensor | None = None, hulls: bool = True,
                   eps_px: float = 1.5, min_hole_px: float = 25.0) -> list[Segment]:
    """Records for one frame from a :class:`~.grg.FrameSeg`.

    Args:
        fs: GRG result (labels ``(H,W)`` + models).
        points: ``(3,H,W)`` points (may require grad: plane ``n, d``, centroids and cylinder
            heights keep the graph).
        K: ``(3,3)``; color: optional ``(3,H,W)``.
    """
    L = fs.labels
    H, W = L.shape
    S = int(fs.type.shape[0])
    if S == 0:
        return []
    dt = points.dtype
    Ln_all = L.cpu().numpy().reshape(-1)
    # counting sort of the pixels by label (NumPy's stable sort is a radix sort for 16-bit keys)
    key = (Ln_all + 1).astype(np.int16 if S < 32000 else np.int32)
    order_np = np.argsort(key, kind="stable")
    cnts = getattr(fs, "counts", None)  # pixel counts per label from the GRG stage (index -1 first)
    cnts = np.bincount(key, minlength=S + 1) if cnts is None else np.asarray(cnts)
    st_np = np.cumsum(cnts) - cnts
    starts = st_np[1:].tolist() + [int(cnts.sum())]
    sel = torch.from_numpy(order_np.astype(np.int64)).to(L.device)
    if hulls:  # bounding boxes of all labels at once (pixels of a label are in raster order)
        nz = cnts[1:] > 0
        s_nz = st_np[1:][nz]
        cols_all = order_np % W
        bb = np.zeros((S, 4), np.int64)
        bb[nz, 0] = order_np[s_nz] // W
        bb[nz, 1] = order_np[s_nz + cnts[1:][nz] - 1] // W + 1
        bb[nz, 2] = np.minimum.reduceat(cols_all, s_nz) if s_nz.size else 0
        bb[nz, 3] = np.maximum.reduceat(cols_all, s_nz) + 1 if s_nz.size else 0
        bbox = bb.tolist()
    Pf = points.reshape(3, -1)
    Ln = L.cpu().numpy() if hulls else None
    out = []
    for k in range(S):
        idx = sel[starts[k]: starts[k + 1]]
        n_pix = int(idx.numel())
        if n_pix == 0:
            continue
        pts3 = Pf.index_select(1, idx)  # (3,N) contiguous: the PCA below is one BLAS product
        cen = pts3.mean(1)
        typ = int(fs.type[k])
        extra = {"rms": float(fs.rms[k]) if hasattr(fs, "rms") else None}
        if typ == 0:
            n, d, lam = _plane_pca3(pts3, cen)
            params = {"normal": n, "d": d}
            extra["plane_eig"] = lam.detach()
        elif typ == 1:
            a = fs.n[k].to(dt)
            o = fs.o[k].to(dt)
            hts = a @ (pts3 - o[:, None])
            params = {"axis": a, "origin": o, "radius": fs.r[k].to(dt), "height": torch.stack([hts.min(), hts.max()])}
        else:
            params = {}
        hull, holes = None, []
        if hulls:
            r0, r1, c0, c1 = bbox[k]
            mask = np.zeros((r1 - r0 + 2, c1 - c0 + 2), np.uint8)
            mask[1:-1, 1:-1] = Ln[r0:r1, c0:c1] == k
            poly, hls = mask_polygons(mask, eps_px, min_area_px=min_hole_px)
            if poly is not None:
                off = np.array([c0 - 1, r0 - 1])
                polys = [poly] + hls
                sizes = [len(q) for q in polys]
                uv = np.concatenate(polys) + off
                if typ == 0:
                    xyz = lift_plane(uv, K, params["normal"], params["d"])
                else:
                    xyz = lift_points(np.clip(uv, 0, [W - 1, H - 1]), points)
                parts = list(torch.split(xyz, sizes))
                hull, holes = parts[0], parts[1:]
        col = None
        if color is not None:
            col = dominant_color(color.reshape(3, -1)[:, idx].T.detach())
        out.append(Segment(id=k, cls=_CLS.get(typ, SurfaceClass.OTHER), n_pixels=n_pix, centroid=cen, params=params,
                           hull=hull, holes=holes, color=col, extra=extra))
    return out
