"""Segment contours: outer polygon with holes from a label mask (OpenCV ``findContours`` with
``RETR_CCOMP`` + ``approxPolyDP``), lifted to 3-D on the segment's primitive."""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = ["mask_polygons", "lift_plane", "lift_points"]


def mask_polygons(mask: np.ndarray, eps_px: float = 1.5, min_area_px: float = 4.0) -> tuple[np.ndarray | None, list[np.ndarray]]:
    """Outer contour (largest) and its holes of a binary mask as ``(N,2)`` pixel ``(u, v)`` arrays,
    thinned by Douglas-Peucker with tolerance ``eps_px`` pixels."""
    import cv2

    m = np.ascontiguousarray(mask.astype(np.uint8))
    # a 3x3 closing removes the one-pixel noise holes (and speeds up the contour bookkeeping)
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    cs, hier = cv2.findContours(m, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if not cs:
        return None, []
    hier = hier[0]
    outer = [i for i in range(len(cs)) if hier[i][3] < 0]
    best = outer[0] if len(outer) == 1 else max(outer, key=lambda i: cv2.contourArea(cs[i]))
    poly = cv2.approxPolyDP(cs[best], eps_px, True)[:, 0, :]
    holes = []
    child = hier[best][2]
    while child >= 0:  # the holes of the chosen outer contour (siblings linked by 'next')
        c = cs[child]
        if len(c) >= 4 and cv2.contourArea(c) >= min_area_px:
            holes.append(cv2.approxPolyDP(c, eps_px, True)[:, 0, :])
        child = hier[child][0]
    return poly, holes


def _rays(uv: np.ndarray, K: Tensor, dtype, device) -> Tensor:
    uvt = torch.as_tensor(uv, dtype=dtype, device=device)
    x = (uvt[:, 0] - K[0, 2]) / K[0, 0]
    y = (uvt[:, 1] - K[1, 2]) / K[1, 1]
    return torch.stack([x, y, torch.ones_like(x)], -1)


def lift_plane(uv: np.ndarray, K: Tensor, normal: Tensor, d: Tensor) -> Tensor:
    """Intersect the pixel rays of ``uv (N,2)`` with the plane ``n . x + d = 0`` -> ``(N,3)``."""
    r = _rays(uv, K, normal.dtype, normal.device)
    den = r @ normal
    den = torch.where(den.abs() < 1e-9, torch.full_like(den, -1e-9), den)
    return r * (-d / den)[:, None]


def lift_points(uv: np.ndarray, points: Tensor) -> Tensor:
    """3-D points of pixels ``uv (N,2)`` from a ``(3,H,W)`` point image."""
    u = torch.as_tensor(uv[:, 0], dtype=torch.long, device=points.device)
    v = torch.as_tensor(uv[:, 1], dtype=torch.long, device=points.device)
    return points[:, v, u].T
