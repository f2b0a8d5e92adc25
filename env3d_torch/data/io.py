"""File readers for depth and colour images (16-bit PNG, NumPy, organized PCD)."""
from __future__ import annotations

import os
import pathlib

import numpy as np

__all__ = ["data_root", "read_depth_file", "read_color_file", "read_png16", "read_pcd_organized"]


def data_root() -> pathlib.Path:
    """Root of the real datasets: ``$ENV3D_DATA`` or ``../shared/data`` next to the project checkout."""
    env = os.environ.get("ENV3D_DATA")
    if env:
        return pathlib.Path(env)
    here = pathlib.Path(__file__).resolve().parents[2]
    return (here / ".." / "shared" / "data").resolve()


def _need_file(path) -> pathlib.Path:
    p = pathlib.Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such file: {p}")
    return p


def read_png16(path) -> np.ndarray:
    """16-bit (or 8-bit) single-channel PNG -> ``(H,W)`` integer array (raw sensor units)."""
    import cv2

    p = _need_file(path)
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"could not decode image {p}")
    if img.ndim != 2:
        raise ValueError(f"{p} is not a single-channel depth image (shape {img.shape})")
    return img


def read_color_file(path) -> np.ndarray:
    """Colour image -> ``(H,W,3)`` uint8 RGB."""
    import cv2

    p = _need_file(path)
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"could not decode image {p}")
    return img[..., ::-1].copy()


def read_pcd_organized(path) -> tuple[np.ndarray, np.ndarray | None]:
    """Organized PCD (via Open3D's tensor reader) -> ``(points (H,W,3) float32 metres, NaN = missing;
    colour (H,W,3) uint8 or None)``."""
    import open3d as o3d

    p = _need_file(path)
    pc = o3d.t.io.read_point_cloud(str(p), remove_nan_points=False, remove_infinite_points=False)
    if "positions" not in pc.point:
        raise ValueError(f"{p} has no xyz positions")
    xyz = pc.point["positions"].numpy().astype(np.float32)
    H, W = _pcd_size(p, xyz.shape[0])
    col = None
    if "colors" in pc.point:
        c = pc.point["colors"].numpy()
        if c.dtype != np.uint8:
            c = np.clip(c * (255.0 if c.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
        col = c.reshape(H, W, 3)
    return xyz.reshape(H, W, 3), col


def _pcd_size(p: pathlib.Path, n: int) -> tuple[int, int]:
    W = H = None
    with open(p, "rb") as f:
        for raw in f:
            line = raw.decode("ascii", "ignore").strip()
            if line.startswith("WIDTH"):
                W = int(line.split()[1])
            elif line.startswith("HEIGHT"):
                H = int(line.split()[1])
            elif line.startswith("DATA"):
                break
    if not W or not H or H == 1 or W * H != n:
        raise ValueError(f"{p} is not an organized point cloud (WIDTH={W}, HEIGHT={H}, points={n})")
    return H, W


def read_depth_file(path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a depth image: ``.png`` -> raw integer ``(H,W)``; ``.npy`` -> as stored;
    ``.pcd`` -> z channel ``(H,W)`` float32 metres (NaN -> 0) and its colour."""
    p = pathlib.Path(path)
    ext = p.suffix.lower()
    if ext == ".png":
        return read_png16(p), None
    if ext == ".npy":
        arr = np.load(_need_file(p), allow_pickle=False)
        if arr.ndim != 2:
            raise ValueError(f"{p}: depth array must be (H,W), got {arr.shape}")
        return arr, None
    if ext == ".pcd":
        xyz, col = read_pcd_organized(p)
        z = np.nan_to_num(xyz[..., 2], nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)
        return z, col
    raise ValueError(f"unsupported depth file type {ext!r} ({p}); use .png, .npy or .pcd")
