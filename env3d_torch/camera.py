"""Pinhole camera: pixel rays, unprojection, projection, and pose <-> TUM row conversions.

Conventions (see CONVENTIONS.md): camera x right, y down, z forward; ``u = fx X / Z + cx`` with
pixel centres at integer coordinates; poses are 4x4, ``T_wc`` maps camera points to world.
"""
from __future__ import annotations

from collections import OrderedDict

import torch
from torch import Tensor

from ._checks import check_float, check_K, check_points, check_shape, check_tensor

__all__ = [
    "pixel_rays",
    "unproject",
    "unproject_depth",
    "project",
    "transform_points",
    "pose_to_tum",
    "tum_to_pose",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "invert_pose",
]

_RAY_CACHE: "OrderedDict[tuple, Tensor]" = OrderedDict()
_RAY_CACHE_SIZE = 16


def _base_grid(H: int, W: int, device, dtype) -> tuple[Tensor, Tensor]:
    v = torch.arange(H, device=device, dtype=dtype).view(H, 1).expand(H, W)
    u = torch.arange(W, device=device, dtype=dtype).view(1, W).expand(H, W)
    return u, v


def pixel_rays(K: Tensor, H: int, W: int) -> Tensor:
    """Rays ``((u-cx)/fx, (v-cy)/fy, 1)`` for every pixel.

    Args:
        K: ``(B, 3, 3)`` intrinsics.
        H, W: image size in pixels.

    Returns:
        ``(B, 3, H, W)`` rays with ``z = 1`` (unprojection is ``depth * rays``). Cached per camera
        (up to 16 cameras) unless ``K`` requires grad, in which case the graph to ``K`` is kept.
    """
    check_K(K)
    if K.requires_grad:
        return _rays(K, H, W)
    key = (K.device, K.dtype, H, W, tuple(K[:, :2, :].reshape(-1).tolist()))
    hit = _RAY_CACHE.get(key)
    if hit is not None:
        _RAY_CACHE.move_to_end(key)
        return hit
    rays = _rays(K, H, W)
    _RAY_CACHE[key] = rays
    if len(_RAY_CACHE) > _RAY_CACHE_SIZE:
        _RAY_CACHE.popitem(last=False)
    return rays


def _rays(K: Tensor, H: int, W: int) -> Tensor:
    u, v = _base_grid(H, W, K.device, K.dtype)
    fx, fy = K[:, 0, 0].view(-1, 1, 1), K[:, 1, 1].view(-1, 1, 1)
    cx, cy = K[:, 0, 2].view(-1, 1, 1), K[:, 1, 2].view(-1, 1, 1)
    s = K[:, 0, 1].view(-1, 1, 1)  # skew (0 for all supported cameras)
    y = (v - cy) / fy
    x = (u - cx - s * y) / fx
    return torch.stack([x, y, torch.ones_like(x)], dim=1)


def unproject_depth(depth: Tensor, K: Tensor) -> Tensor:
    """Depth ``(B,1,H,W)`` metres and ``K (B,3,3)`` -> points ``(B,3,H,W)``; ``0`` where depth is 0.

    Differentiable w.r.t. ``depth`` and ``K``.
    """
    check_float(depth, "depth")
    check_shape(depth, "depth", (None, 1, None, None))
    check_K(K, batch=depth.shape[0])
    rays = pixel_rays(K.to(depth.dtype), depth.shape[2], depth.shape[3])
    return depth * rays


def unproject(frames, K: Tensor | None = None) -> Tensor:
    """Unproject a :class:`~env3d_torch.Frames` batch (or a depth tensor with ``K``) to points.

    Args:
        frames: ``Frames`` or depth ``(B,1,H,W)`` metres.
        K: ``(B,3,3)``, only when ``frames`` is a depth tensor.

    Returns:
        ``(B, 3, H, W)`` camera-frame points in metres, ``0`` where invalid.
    """
    from .frames import Frames

    if isinstance(frames, Frames):
        if K is not None:
            raise TypeError("K must not be given together with Frames (they carry their intrinsics)")
        return unproject_depth(frames.depth, frames.K)
    if isinstance(frames, Tensor):
        if K is None:
            raise TypeError("K is required when unproject is called with a depth tensor")
        return unproject_depth(frames, K)
    raise TypeError(f"frames must be Frames or a depth tensor, got {type(frames).__name__}")


def project(points: Tensor, K: Tensor, eps: float = 1e-9) -> tuple[Tensor, Tensor]:
    """Project camera-frame points to pixels.

    Args:
        points: ``(B, 3, ...)`` (e.g. ``(B,3,H,W)`` or ``(B,3,N)``) metres.
        K: ``(B, 3, 3)``.

    Returns:
        ``uv`` ``(B, 2, ...)`` pixel coordinates and ``z`` ``(B, 1, ...)``; points with
        ``z <= eps`` get ``uv = 0`` (check ``z > 0``).
    """
    check_float(points, "points")
    if points.dim() < 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (B, 3, ...), got {tuple(points.shape)}")
    check_K(K, batch=points.shape[0])
    B = points.shape[0]
    flat = points.reshape(B, 3, -1)
    z = flat[:, 2:3]
    front = z > eps
    zs = torch.where(front, z, torch.ones_like(z))
    x = flat[:, 0:1] / zs
    y = flat[:, 1:2] / zs
    fx, fy = K[:, 0, 0].view(B, 1, 1), K[:, 1, 1].view(B, 1, 1)
    cx, cy = K[:, 0, 2].view(B, 1, 1), K[:, 1, 2].view(B, 1, 1)
    s = K[:, 0, 1].view(B, 1, 1)
    u = fx * x + s * y + cx
    v = fy * y + cy
    uv = torch.cat([u, v], 1) * front
    return uv.reshape(B, 2, *points.shape[2:]), z.reshape(B, 1, *points.shape[2:])


def transform_points(T: Tensor, points: Tensor) -> Tensor:
    """Apply ``T (B,4,4)`` to points ``(B,3,...)`` (or ``(B,N,3)`` when the last dim is 3 and dim 1 is not)."""
    check_float(T, "T")
    check_shape(T, "T", (None, 4, 4))
    check_tensor(points, "points")
    B = T.shape[0]
    if points.dim() == 3 and points.shape[-1] == 3 and points.shape[1] != 3:
        return points @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
    flat = points.reshape(points.shape[0], 3, -1)
    out = T[:, :3, :3] @ flat + T[:, :3, 3:4]
    return out.reshape(points.shape) if points.shape[0] == B else out


def invert_pose(T: Tensor) -> Tensor:
    """Inverse of rigid transforms ``(..., 4, 4)``."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1
    return out


def quat_to_rotmat(q: Tensor) -> Tensor:
    """Quaternions ``(..., 4)`` as ``(qx, qy, qz, qw)`` (TUM order) -> rotations ``(..., 3, 3)``."""
    check_float(q, "q")
    if q.shape[-1] != 4:
        raise ValueError(f"q must have shape (..., 4), got {tuple(q.shape)}")
    n = q.norm(dim=-1, keepdim=True)
    if (n < 1e-12).any():
        raise ValueError("q contains zero-norm quaternions")
    x, y, z, w = (q / n).unbind(-1)
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return R.reshape(*q.shape[:-1], 3, 3)


def rotmat_to_quat(R: Tensor) -> Tensor:
    """Rotations ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` as ``(qx, qy, qz, qw)``, ``qw >= 0``.

    Uses the numerically stable branch selection (largest diagonal term).
    """
    check_float(R, "R")
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {tuple(R.shape)}")
    m = R.reshape(-1, 3, 3)
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    tr = m00 + m11 + m22
    cand = torch.stack(
        [
            torch.stack([m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1], 1 + tr], -1),
            torch.stack([1 + m00 - m11 - m22, m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0], m[:, 2, 1] - m[:, 1, 2]], -1),
            torch.stack([m[:, 0, 1] + m[:, 1, 0], 1 - m00 + m11 - m22, m[:, 1, 2] + m[:, 2, 1], m[:, 0, 2] - m[:, 2, 0]], -1),
            torch.stack([m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1], 1 - m00 - m11 + m22, m[:, 1, 0] - m[:, 0, 1]], -1),
        ],
        1,
    )  # (N, 4 branches, 4)
    key = torch.stack([tr, m00, m11, m22], -1)
    best = key.argmax(-1)
    q = cand[torch.arange(m.shape[0], device=R.device), best]
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[:, 3:4] < 0, -q, q)
    return q.reshape(*R.shape[:-2], 4)


def pose_to_tum(T: Tensor) -> Tensor:
    """Poses ``(..., 4, 4)`` -> TUM rows ``(..., 7)``: ``tx ty tz qx qy qz qw``."""
    check_float(T, "T")
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"T must have shape (..., 4, 4), got {tuple(T.shape)}")
    return torch.cat([T[..., :3, 3], rotmat_to_quat(T[..., :3, :3])], -1)


def tum_to_pose(row: Tensor) -> Tensor:
    """TUM rows ``(..., 7)`` (``tx ty tz qx qy qz qw``) -> poses ``(..., 4, 4)``."""
    check_float(row, "row")
    if row.shape[-1] != 7:
        raise ValueError(f"row must have shape (..., 7), got {tuple(row.shape)}")
    T = torch.zeros(*row.shape[:-1], 4, 4, dtype=row.dtype, device=row.device)
    T[..., :3, :3] = quat_to_rotmat(row[..., 3:])
    T[..., :3, 3] = row[..., :3]
    T[..., 3, 3] = 1
    return T
