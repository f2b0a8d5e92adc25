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

With ``return_planes=True`` each also returns, per label, the plane and the area of its hull as
that method describes it (Table 6.11's hull area error): ERS the concave hull of its inliers by
alpha shapes (SPEC 4.6: ``alpha = 0.05 m``; :func:`alpha_shape_area`), the ``segment_plane`` loop the
convex hull of its inliers on the plane, ``detect_planar_patches`` its oriented box (the two
largest extents).
"""
from __future__ import annotations

import numpy as np

__all__ = ["ers_segment", "o3d_plane_loop", "o3d_planar_patches", "alpha_shape_area", "convex_hull_area"]


def _towards_camera(model) -> tuple[np.ndarray, float]:
    """Open3D plane ``(a, b, c, d)`` as ``n, d`` with the normal towards the camera (``d >= 0``)."""
    m = np.asarray(model, np.float64)
    m = m / np.linalg.norm(m[:3])
    return (-m[:3], float(-m[3])) if m[3] < 0 else (m[:3], float(m[3]))


def _plane_coords(pts: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """2-D coordinates ``(N,2)`` of ``pts (N,3)`` in an orthonormal basis of the plane with ``normal``."""
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n)
    t = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(n, t)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    return np.stack([pts @ e1, pts @ e2], 1)


def alpha_shape_area(pts: np.ndarray, normal: np.ndarray, alpha: float = 0.05) -> float:
    """Area (m^2) of the alpha shape (concave hull) of ``pts (N,3)`` projected onto the plane with
    ``normal``: the Delaunay triangles (SciPy / Qhull) whose circumradius is below ``alpha`` m."""
    from scipy.spatial import Delaunay, QhullError

    if len(pts) < 3:
        return 0.0
    xy = _plane_coords(np.asarray(pts, np.float64), normal)
    try:
        tri = Delaunay(xy)
    except (QhullError, ValueError):
        return 0.0
    a, b, c = (xy[tri.simplices[:, i]] for i in range(3))
    la, lb, lc = np.linalg.norm(b - c, axis=1), np.linalg.norm(a - c, axis=1), np.linalg.norm(a - b, axis=1)
    area = 0.5 * np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
    R = la * lb * lc / np.maximum(4 * area, 1e-300)
    return float(area[R < alpha].sum())


def convex_hull_area(pts: np.ndarray, normal: np.ndarray) -> float:
    """Area (m^2) of the 2-D convex hull (SciPy / Qhull) of ``pts (N,3)`` projected onto the plane."""
    from scipy.spatial import ConvexHull, QhullError

    if len(pts) < 3:
        return 0.0
    try:
        return float(ConvexHull(_plane_coords(np.asarray(pts, np.float64), normal)).volume)
    except (QhullError, ValueError):
        return 0.0


def _cloud(points: np.ndarray, valid: np.ndarray):
    import open3d as o3d

    idx = np.flatnonzero(valid.reshape(-1))
    xyz = points.reshape(-1, 3)[idx].astype(np.float64)
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz)), idx


def o3d_plane_loop(points: np.ndarray, valid: np.ndarray, d_a: float = 0.02, min_inliers: int = 150,
                   max_planes: int = 20, seed: int = 0, return_planes: bool = False):
    """Sequential Open3D RANSAC planes on ``points (H,W,3)``; returns labels ``(H,W)`` (and with
    ``return_planes`` a list of ``{"normal", "d", "area"}`` per label, area of the convex hull of the
    inliers on the plane, m^2)."""
    import open3d as o3d

    o3d.utility.random.seed(seed)
    H, W = valid.shape
    lab = np.full(H * W, -1, np.int64)
    pc, idx = _cloud(points, valid)
    xyz = np.asarray(pc.points)
    rest = np.arange(len(idx))
    planes = []
    for k in range(max_planes):
        if len(rest) < min_inliers:
            break
        sub = pc.select_by_index(rest.tolist())
        model, inl = sub.segment_plane(d_a, 3, 200)
        if len(inl) < min_inliers:
            break
        inl = np.asarray(inl)
        lab[idx[rest[inl]]] = k
        if return_planes:
            n, d = _towards_camera(model)
            planes.append({"normal": n, "d": d, "area": convex_hull_area(xyz[rest[inl]], n)})
        rest = np.delete(rest, inl)
    return (lab.reshape(H, W), planes) if return_planes else lab.reshape(H, W)


def ers_segment(points: np.ndarray, valid: np.ndarray, d_th: float = 0.06, d_a: float = 0.04, voxel: float = 0.03,
                min_inliers: int = 50, seed: int = 0, alpha: float = 0.05, return_planes: bool = False):
    """ERS (Algorithm 8, simplified as described in the module doc); returns labels ``(H,W)`` (and
    with ``return_planes`` a list of ``{"normal", "d", "area"}`` per label, area of the alpha-shape
    concave hull (``alpha`` m) of the plane's voxel inliers projected onto the plane, m^2)."""
    import open3d as o3d

    o3d.utility.random.seed(seed)
    H, W = valid.shape
    lab = np.full(H * W, -1, np.int64)
    pc, idx = _cloud(points, valid)
    planes = []
    if len(idx) == 0:
        return (lab.reshape(H, W), planes) if return_planes else lab.reshape(H, W)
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
            model, inl = sub.segment_plane(d_a, 3, 200)
            if len(inl) < min_inliers:
                break
            inl = np.asarray(inl)
            vlab[rest[inl]] = nxt
            if return_planes:
                n, d = _towards_camera(model)
                vp = np.asarray(down.points)[rest[inl]]
                vp = vp - np.outer(vp @ n + d, n)  # projected onto the plane (Algorithm 8)
                planes.append({"normal": n, "d": d, "area": alpha_shape_area(vp, n, alpha)})
            nxt += 1
            rest = np.delete(rest, inl)
    lab[idx] = vlab[inv]
    return (lab.reshape(H, W), planes) if return_planes else lab.reshape(H, W)


def o3d_planar_patches(points: np.ndarray, valid: np.ndarray, d_fit: float = 0.02, knn: int = 30,
                       return_planes: bool = False):
    """Open3D ``detect_planar_patches``; pixels join the patch whose plane they fit within ``d_fit``
    and whose oriented box contains them (first match). With ``return_planes`` also a list of
    ``{"normal", "d", "area"}`` per label (area = the box's two largest extents, m^2)."""
    import open3d as o3d

    H, W = valid.shape
    lab = np.full(H * W, -1, np.int64)
    pc, idx = _cloud(points, valid)
    if len(idx) < 10:
        return (lab.reshape(H, W), []) if return_planes else lab.reshape(H, W)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn))
    boxes = pc.detect_planar_patches(normal_variance_threshold_deg=60, coplanarity_deg=75, outlier_ratio=0.75,
                                     min_plane_edge_length=0, min_num_points=0,
                                     search_param=o3d.geometry.KDTreeSearchParamKNN(knn=knn))
    xyz = np.asarray(pc.points)
    out = np.full(len(idx), -1, np.int64)
    planes = []
    for k, ob in enumerate(boxes):
        R = np.asarray(ob.R)
        c = np.asarray(ob.center)
        e = np.asarray(ob.extent)
        ext = e / 2 + d_fit
        q = (xyz - c) @ R
        inside = np.all(np.abs(q) <= ext, axis=1) & (out < 0)
        out[inside] = k
        if return_planes:
            j = int(np.argmin(e))  # the box's thin axis is the patch normal
            n = R[:, j] * (-1.0 if R[:, j] @ c > 0 else 1.0)
            planes.append({"normal": n, "d": float(-n @ c), "area": float(np.prod(np.delete(e, j)))})
    lab[idx] = out
    return (lab.reshape(H, W), planes) if return_planes else lab.reshape(H, W)
