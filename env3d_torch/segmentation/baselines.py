"""Baselines of Table 6.11 (planes only), returning label images ``(H,W)`` int64 (-1 none) so they
are scored exactly like :func:`env3d_torch.segment`.

* :func:`ers_segment` - ERS (Algorithm 8), simplified: Euclidean clustering (Open3D DBSCAN with
  ``eps = d_th``, ``min_points = 10``, on a voxel-downsampled cloud), then sequential RANSAC planes
  per cluster (Open3D ``segment_plane``, inlier distance ``d_a``) until fewer than ``min_inliers``
  points remain; every pixel takes the plane label of its voxel. The alpha-shape hull of the source
  is left to :mod:`.contours` (the label image carries the same information).
* :func:`o3d_plane_loop` - repeated Open3D ``segment_plane`` on the whole cloud.
* :func:`o3d_planar_patches` - Open3D ``detect_planar_patches`` (oriented patches), pixels assigned
  to the patch whose plane they fit and whose extent contains them.
"""
from __future__ import annotations

import numpy as np

__all__ = ["ers_segment", "o3d_plane_loop", "o3d_planar_patches"]


def _cloud(points: np.ndarray, valid: np.ndarray):
    import open3d as o3d

    idx = np.flatnonzero(valid.reshape(-1))
    xyz = points.reshape(-1, 3)[idx].astype(np.float64)
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz)), idx


def o3d_plane_loop(points: np.ndarray, valid: np.ndarray, d_a: float = 0.02, min_inliers: int = 150,
                   max_planes: int = 20, seed: int = 0) -> np.ndarray:
    """Sequential Open3D RANSAC planes on ``points (H,W,3)``; returns labels ``(H,W)``."""
    import open3d as o3d

    o3d.utility.random.seed(seed)
    H, W = valid.shape
    lab = np.full(H * W, -1, np.int64)
    pc, idx = _cloud(points, valid)
    rest = np.arange(len(idx))
    for k in range(max_planes):
        if len(rest) < min_inliers:
            break
        sub = pc.select_by_index(rest.tolist())
        _, inl = sub.segment_plane(d_a, 3, 200)
        if len(inl) < min_inliers:
            break
        inl = np.asarray(inl)
        lab[idx[rest[inl]]] = k
        rest = np.delete(rest, inl)
    return lab.reshape(H, W)


def ers_segment(points: np.ndarray, valid: np.ndarray, d_th: float = 0.06, d_a: float = 0.04, voxel: float = 0.03,
                min_inliers: int = 50, seed: int = 0) -> np.ndarray:
    """ERS (Algorithm 8, simplified as described in the module doc); returns labels ``(H,W)``."""
    import open3d as o3d

    o3d.utility.random.seed(seed)
    H, W = valid.shape
    lab = np.full(H * W, -1, np.int64)
    pc, idx = _cloud(points, valid)
    if len(idx) == 0:
        return lab.reshape(H, W)
    xyz = np.asarray(pc.points)
    vox = np.floor(xyz / voxel).astype(np.int64)
    _, first, inv = np.unique(vox, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    down = pc.select_by_index(first.tolist())
    cl = np.asarray(down.cluster_dbscan(eps=d_th, min_points=10))
    vlab = np.full(len(first), -1, np.int64)
    nxt = 0
    for c in range(cl.max() + 1 if cl.size else 0):
        rest = np.flatnonzero(cl == c)
        while len(rest) >= min_inliers:
            sub = down.select_by_index(rest.tolist())
            _, inl = sub.segment_plane(d_a, 3, 200)
            if len(inl) < min_inliers:
                break
            inl = np.asarray(inl)
            vlab[rest[inl]] = nxt
            nxt += 1
            rest = np.delete(rest, inl)
    lab[idx] = vlab[inv]
    return lab.reshape(H, W)


def o3d_planar_patches(points: np.ndarray, valid: np.ndarray, d_fit: float = 0.02, knn: int = 30) -> np.ndarray:
    """Open3D ``detect_planar_patches``; pixels join the patch whose plane they fit within ``d_fit``
    and whose oriented box contains them (first match)."""
    import open3d as o3d

    H, W = valid.shape
    lab = np.full(H * W, -1, np.int64)
    pc, idx = _cloud(points, valid)
    if len(idx) < 10:
        return lab.reshape(H, W)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn))
    boxes = pc.detect_planar_patches(normal_variance_threshold_deg=60, coplanarity_deg=75, outlier_ratio=0.75,
                                     min_plane_edge_length=0, min_num_points=0,
                                     search_param=o3d.geometry.KDTreeSearchParamKNN(knn=knn))
    xyz = np.asarray(pc.points)
    out = np.full(len(idx), -1, np.int64)
    for k, ob in enumerate(boxes):
        R = np.asarray(ob.R)
        c = np.asarray(ob.center)
        ext = np.asarray(ob.extent) / 2 + d_fit
        q = (xyz - c) @ R
        inside = np.all(np.abs(q) <= ext, axis=1) & (out < 0)
        out[inside] = k
    lab[idx] = out
    return lab.reshape(H, W)
