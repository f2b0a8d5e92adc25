"""Readers for the real datasets in ``data_root()`` (see ``docs/datasets.md``). Each returns
:class:`~env3d_torch.Frames` (depth in metres, ``K``, colour where there is some) and the ground truth
the dataset has:

* :func:`read_pcl_organized` - PCL organized Kinect clouds (``.pcd``): depth = z channel, colour from
  the rgb field, ``K`` fitted exactly from the organized xyz by least squares (or a preset).
* :func:`read_open3d_rgbd` - Open3D's RGB-D sample (``depth/``, ``color/``, ``trajectory.log`` ground
  truth, ``odometry.log`` as ``pose_guess``); :func:`read_open3d_single` for ``other_formats/``.
* :func:`read_abw` - SegComp ABW range images (Hoover et al. 1996): metric depth, ``K``, GT labels.
* :func:`read_cape` - the CAPE example frame with its OpenCV calibration (``calib_params.xml``).
* :func:`open_dataset` - dispatch by name (the keys of ``configs/data/<name>.yaml``).
"""
from __future__ import annotations

import json
import os
import pathlib
import re
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor

from ..frames import Frames
from .io import _need_file, read_color_file, read_pcd_organized, read_png16
from .tum import INTRINSICS, intrinsics_matrix, resolve_intrinsics

__all__ = [
    "KINECT_INTRINSICS", "fit_intrinsics", "read_pcl_organized", "read_log_trajectory", "read_open3d_rgbd",
    "read_open3d_single", "ABW_CALIBRATION", "abw_calibration", "abw_to_depth", "read_abw", "read_cape_calibration",
    "read_cape", "open_dataset", "abw_segment_labels",
]

#: Kinect / PrimeSense defaults ``(fx, fy, cx, cy)`` (Open3D's ``PrimeSenseDefault``).
KINECT_INTRINSICS = INTRINSICS["default"]


def _need_dir(path: Any, what: str = "folder") -> pathlib.Path:
    if path is None:
        raise TypeError(f"path must name a {what}, got None")
    p = pathlib.Path(os.fspath(path)).expanduser()
    if not p.is_dir():
        raise FileNotFoundError(f"no such {what}: {p}")
    return p


# ------------------------------------------------------------------------------ PCL organized
def _line_fit(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Least squares ``b = f a + c`` (centred normal equations, well conditioned)."""
    am, bm = a.mean(), b.mean()
    da = a - am
    den = float(da @ da)
    if not den > 0:
        raise ValueError("cannot fit intrinsics: all valid points lie on one image row / column ray")
    f = float(da @ (b - bm)) / den
    return f, float(bm - f * am)


def fit_intrinsics(xyz: Any, min_points: int = 16) -> tuple[tuple[float, float, float, float], float]:
    """Pinhole intrinsics of an organized cloud by linear least squares.

    For every valid pixel ``(u, v)`` with point ``(x, y, z)``: ``u = fx x/z + cx``, ``v = fy y/z + cy``
    (two independent 2-parameter line fits). Exact for clouds made by unprojecting a depth image.

    Args:
        xyz: ``(H, W, 3)`` metres, NaN / ``z <= 0`` = missing (NumPy or torch).
        min_points: fewer valid points raise ``ValueError``.

    Returns:
        ``((fx, fy, cx, cy), rms)`` with ``rms`` the reprojection residual in pixels.
    """
    a = xyz.detach().cpu().numpy() if isinstance(xyz, Tensor) else np.asarray(xyz)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"xyz must have shape (H, W, 3), got {a.shape}")
    a = a.astype(np.float64)
    H, W, _ = a.shape
    m = np.isfinite(a).all(-1) & (a[..., 2] > 0)
    if int(m.sum()) < min_points:
        raise ValueError(f"xyz has only {int(m.sum())} valid points; cannot fit intrinsics")
    v, u = np.nonzero(m)
    p = a[m]
    xz, yz = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    fx, cx = _line_fit(xz, u.astype(np.float64))
    fy, cy = _line_fit(yz, v.astype(np.float64))
    if not (fx > 0 and fy > 0):
        raise ValueError(f"fitted focal lengths are not positive (fx={fx:.3g}, fy={fy:.3g}): not a pinhole cloud")
    res = np.concatenate([fx * xz + cx - u, fy * yz + cy - v])
    return (float(fx), float(fy), float(cx), float(cy)), float(np.sqrt(np.mean(res ** 2)))


def read_pcl_organized(
    paths: str | os.PathLike | Sequence[str | os.PathLike],
    intrinsics: Any = "fit",
    with_color: bool = True,
) -> Frames:
    """Organized PCD files (PCL test data: 640x480 Kinect clouds) as one batch of frames.

    Args:
        paths: one ``.pcd`` file, a list of them (same size), or a folder (all ``*.pcd``, sorted).
        intrinsics: ``"fit"`` (least squares from the organized xyz, exact; per frame), ``"kinect"``
            (525, 525, 319.5, 239.5) or any spec of :func:`~env3d_torch.data.tum.resolve_intrinsics`.
        with_color: attach the rgb field as ``color``.

    Returns:
        :class:`Frames` with depth = z channel (metres, NaN -> 0), ``meta["files"]`` and, when fitted,
        ``meta["fit_rms_px"]`` (reprojection residual per frame, pixels).

    Raises:
        FileNotFoundError: missing file / folder.  ValueError: not organized, sizes differ, bad intrinsics.
    """
    if isinstance(paths, (str, os.PathLike)):
        p = pathlib.Path(os.fspath(paths))
        if p.is_dir():
            files = sorted(p.glob("*.pcd"))
            if not files:
                raise FileNotFoundError(f"no .pcd files in {p}")
        else:
            files = [_need_file(p)]
    else:
        files = [_need_file(f) for f in paths]
        if not files:
            raise ValueError("paths must name at least one .pcd file")
    fit = isinstance(intrinsics, str) and intrinsics.lower() == "fit"
    fixed = None
    if not fit:
        fixed = KINECT_INTRINSICS if isinstance(intrinsics, str) and intrinsics.lower() == "kinect" else resolve_intrinsics(intrinsics)
    Z, C, Ks, rms = [], [], [], []
    for f in files:
        xyz, col = read_pcd_organized(f)
        z = xyz[..., 2].copy()
        bad = ~np.isfinite(xyz).all(-1)
        z[bad] = 0.0
        Z.append(z.astype(np.float32))
        C.append(col)
        if fit:
            k, r = fit_intrinsics(xyz)
            Ks.append(k)
            rms.append(r)
        else:
            Ks.append(fixed)
    if len({z.shape for z in Z}) != 1:
        raise ValueError(f"PCD files differ in size: {sorted({z.shape for z in Z})}")
    K = torch.stack([intrinsics_matrix(*k) for k in Ks])
    color = np.stack(C) if with_color and all(c is not None for c in C) else None
    fr = Frames.from_depth(np.stack(Z), K, color=color)
    fr.meta.update(files=[str(f) for f in files])
    if fit:
        fr.meta["fit_rms_px"] = rms
    return fr


# ------------------------------------------------------------------------------ Open3D sample
def read_log_trajectory(path: str | os.PathLike) -> tuple[np.ndarray, Tensor]:
    """Open3D / Redwood ``.log`` trajectory: per entry a line of 3 ints and a 4x4 matrix.

    Returns ``(meta (N, 3) int64, T (N, 4, 4) float64)``; for ``trajectory.log`` / ``odometry.log``
    the matrices are camera-to-world poses."""
    p = _need_file(path)
    rows = [ln.split() for ln in p.read_text().splitlines() if ln.strip()]
    if len(rows) % 5:
        raise ValueError(f"{p}: a .log file has 5 lines per entry (3 ids, then a 4x4 matrix); got {len(rows)} lines")
    try:
        meta = np.array([[int(x) for x in rows[k]] for k in range(0, len(rows), 5)], np.int64).reshape(-1, 3)
        T = np.array([[[float(x) for x in rows[k + 1 + r]] for r in range(4)] for k in range(0, len(rows), 5)], np.float64)
    except ValueError as e:
        raise ValueError(f"{p}: bad .log entry ({e})") from None
    return meta, torch.as_tensor(T.reshape(-1, 4, 4))


def _camera_json(path: pathlib.Path) -> tuple[float, float, float, float]:
    d = json.loads(path.read_text())
    m = np.asarray(d["intrinsic_matrix"], np.float64).reshape(3, 3).T  # column-major in Open3D's json
    return float(m[0, 0]), float(m[1, 1]), float(m[0, 2]), float(m[1, 2])


def read_open3d_rgbd(
    path: str | os.PathLike,
    depth_scale: float = 1000.0,
    intrinsics: Any = None,
    with_color: bool = True,
    max_frames: int | None = None,
) -> tuple[Frames, Tensor | None]:
    """Open3D's RGB-D sample folder: ``rgbd.match`` (or sorted ``depth/*.png`` / ``color/*.jpg``),
    ``camera_primesense.json``, ``trajectory.log`` (ground truth) and ``odometry.log``.

    Args:
        path: the folder.  depth_scale: raw units per metre (1000: millimetres).
        intrinsics: ``None`` = ``camera_primesense.json`` if present, else Kinect defaults; or any spec
            of :func:`~env3d_torch.data.tum.resolve_intrinsics`.
        with_color: load the colour images.  max_frames: keep the first this many.

    Returns:
        ``(frames, gt_T_wc (N, 4, 4) float64 or None)``; ``frames.pose_guess`` holds ``odometry.log``
        poses when present (camera to world).
    """
    root = _need_dir(path)
    match = root / "rgbd.match"
    if match.is_file():
        pairs = [ln.split() for ln in match.read_text().splitlines() if ln.strip()]
        d_files = [root / p[0] for p in pairs]
        c_files = [root / p[1] for p in pairs if len(p) > 1]
    else:
        d_files = sorted((root / "depth").glob("*.png"))
        c_files = sorted([*(root / "color").glob("*.jpg"), *(root / "color").glob("*.png")])
    if not d_files:
        raise FileNotFoundError(f"no depth images in {root} (rgbd.match or depth/*.png)")
    if max_frames is not None:
        if int(max_frames) < 1:
            raise ValueError(f"max_frames must be a positive int or None, got {max_frames!r}")
        d_files, c_files = d_files[: int(max_frames)], c_files[: int(max_frames)]
    if intrinsics is None:
        cam = root / "camera_primesense.json"
        k = _camera_json(cam) if cam.is_file() else KINECT_INTRINSICS
    else:
        k = resolve_intrinsics(intrinsics)
    D = np.stack([read_png16(f) for f in d_files])
    C = None
    if with_color:
        if len(c_files) != len(d_files):
            raise FileNotFoundError(f"{root}: {len(d_files)} depth but {len(c_files)} colour images")
        C = np.stack([read_color_file(f) for f in c_files])
    n = len(d_files)
    gt = None
    if (root / "trajectory.log").is_file():
        gt = read_log_trajectory(root / "trajectory.log")[1][:n]
    guess = None
    if (root / "odometry.log").is_file():
        odo = read_log_trajectory(root / "odometry.log")[1][:n]
        guess = odo if odo.shape[0] == n else None
    fr = Frames.from_depth(D, intrinsics_matrix(*k), depth_scale=depth_scale, color=C,
                           pose_guess=None if guess is None else guess.to(torch.float32))
    fr.meta.update(files=[str(f) for f in d_files])
    if guess is not None:
        fr.meta["odometry_T_wc"] = guess
    return fr, (gt if gt is not None and gt.shape[0] == n else None)


def read_open3d_single(
    depth_path: str | os.PathLike,
    color_path: str | os.PathLike | None = None,
    fmt: str = "tum",
    intrinsics: Any = "default",
) -> Frames:
    """One frame of ``open3d_rgbd/other_formats``: ``fmt`` ``"tum"`` (16-bit PNG, 5000 per metre),
    ``"sun"`` (SUN RGB-D: bit-rotated millimetres) or ``"nyu"`` (NYU v2 raw disparity ``.pgm``);
    SUN and NYU are converted by Open3D's ``RGBDImage.create_from_sun_format`` / ``..._nyu_format``.
    ``intrinsics`` defaults to the Kinect preset (the files carry none)."""
    fmt = fmt.lower()
    if fmt not in ("tum", "sun", "nyu"):
        raise ValueError(f"fmt must be 'tum', 'sun' or 'nyu', got {fmt!r}")
    k = resolve_intrinsics(intrinsics)
    raw = read_png16(depth_path)
    col = read_color_file(color_path) if color_path is not None else None
    if fmt == "tum":
        return Frames.from_depth(raw, intrinsics_matrix(*k), depth_scale=5000.0, color=col)
    import open3d as o3d

    c_img = o3d.geometry.Image(col if col is not None else np.zeros((*raw.shape, 3), np.uint8))
    make = o3d.geometry.RGBDImage.create_from_sun_format if fmt == "sun" else o3d.geometry.RGBDImage.create_from_nyu_format
    rgbd = make(c_img, o3d.geometry.Image(np.ascontiguousarray(raw.astype(np.uint16))), convert_rgb_to_intensity=False)
    z = np.asarray(rgbd.depth, dtype=np.float32).copy()
    return Frames.from_depth(z, intrinsics_matrix(*k), color=col)


# ------------------------------------------------------------------------------ ABW (SegComp)
#: Per-image ABW constants ``(OFFSET mm, SCAL, F px, C)``: images 0, 19, 21, 25, 27, 28, 29 use the
#: first set, all others the second (SegComp calibration, see the data README).
ABW_CALIBRATION = {
    "a": (785.410786, 0.773545, -1610.981722, 1.4508),
    "b": (771.016866, 0.791686, -1586.072821, 1.4508),
}
_ABW_A = (0, 19, 21, 25, 27, 28, 29)


def abw_calibration(index: int) -> dict:
    """ABW calibration of image ``index``: ``offset`` (mm), ``scal``, ``F`` (px), ``C`` and the pinhole
    ``fx = |F|``, ``fy = C |F|``, ``cx = cy = 255``."""
    off, scal, F, C = ABW_CALIBRATION["a" if int(index) in _ABW_A else "b"]
    return dict(offset=off, scal=scal, F=F, C=C, fx=abs(F), fy=C * abs(F), cx=255.0, cy=255.0)


def abw_to_depth(R: Any, index: int) -> np.ndarray:
    """8-bit ABW range ``R (H, W)`` -> depth along the optical axis in metres:
    ``D = R / SCAL + OFFSET`` millimetres, ``R = 0`` -> 0 (no data)."""
    c = abw_calibration(index)
    R = np.asarray(R, np.float64)
    return np.where(R > 0, (R / c["scal"] + c["offset"]) / 1000.0, 0.0).astype(np.float32)


_ABW_RE = re.compile(r"^(.*)\.(\d+)\.range$")


def read_abw(path: str | os.PathLike, indices: Sequence[int] | None = None) -> tuple[Frames, Tensor | None]:
    """SegComp ABW range images with ground truth.

    Args:
        path: one ``abw.test.N.range`` file, or the folder holding them.
        indices: image numbers to read from the folder (default: every ``*.N.range`` there, sorted).

    Returns:
        ``(frames (B, 1, 512, 512) metres with per-image K, labels (B, H, W) int64 or None)``; ``labels``
        are the raw ``.gt-seg`` values (0 = no data, 1 / 2 = unlabelled / edge, regions from 10), as
        :func:`env3d_torch.eval.hoover_compare` expects with its default ``ignore_below=10``.
        ``frames.meta["indices"]`` lists the image numbers.

    Raises:
        FileNotFoundError: missing file / folder / index.
    """
    from PIL import Image

    p = pathlib.Path(os.fspath(path))
    if p.is_dir():
        found = {}
        for f in p.glob("*.range"):
            m = _ABW_RE.match(f.name)
            if m:
                found[int(m.group(2))] = f
        if indices is None:
            indices = sorted(found)
        files = []
        for i in indices:
            if int(i) not in found:
                raise FileNotFoundError(f"no ABW image {i} in {p} (expected e.g. {p / f'abw.test.{i}.range'})")
            files.append(found[int(i)])
        if not files:
            raise FileNotFoundError(f"no ABW .range files in {p}")
    else:
        f = _need_file(p)
        m = _ABW_RE.match(f.name)
        if not m:
            raise ValueError(f"{f} is not named like abw.test.N.range (the image number selects the calibration)")
        files = [f]
    idx = [int(_ABW_RE.match(f.name).group(2)) for f in files]
    Z, Ks, L = [], [], []
    for f, i in zip(files, idx):
        R = np.array(Image.open(f))
        if R.ndim != 2:
            raise ValueError(f"{f}: expected a single-channel range image, got shape {R.shape}")
        Z.append(abw_to_depth(R, i))
        c = abw_calibration(i)
        Ks.append(intrinsics_matrix(c["fx"], c["fy"], c["cx"], c["cy"]))
        g = f.with_name(f.name[: -len(".range")] + ".gt-seg")
        L.append(np.array(Image.open(g)).astype(np.int64) if g.is_file() else None)
    fr = Frames.from_depth(np.stack(Z), torch.stack(Ks))
    fr.meta.update(indices=idx, files=[str(f) for f in files])
    labels = torch.as_tensor(np.stack(L)) if all(x is not None for x in L) else None
    return fr, labels


def abw_segment_labels(labels: Any, ignore_below: int = 10) -> Tensor:
    """Raw ABW ``.gt-seg`` labels -> the library's label convention ``(B, H, W)`` int64: region ids
    (``>= ignore_below``) kept, everything else (no data, unlabelled, edge) ``-1``."""
    L = labels if isinstance(labels, Tensor) else torch.as_tensor(np.asarray(labels))
    if L.is_floating_point() or L.dtype == torch.bool:
        raise TypeError(f"labels must be integer, got {L.dtype}")
    L = L.to(torch.int64)
    return torch.where(L >= ignore_below, L, torch.full_like(L, -1))


# ------------------------------------------------------------------------------ CAPE example
def read_cape_calibration(path: str | os.PathLike) -> dict:
    """CAPE's ``calib_params.xml`` (OpenCV FileStorage) -> dict of float64 arrays ``K_rgb``,
    ``dist_rgb``, ``K_ir``, ``dist_ir``, ``R`` (3x3) and ``t`` (3,) mm: ``X_rgb = R X_ir + t``."""
    import cv2

    p = _need_file(path)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise ValueError(f"cannot parse {p} as an OpenCV FileStorage file")
    try:
        names = dict(K_rgb="RGB_intrinsic_params", dist_rgb="RGB_distortion_coefficients", K_ir="IR_intrinsic_params",
                     dist_ir="IR_distortion_coefficients", R="Rotation", t="Translation")
        out = {}
        for k, n in names.items():
            m = fs.getNode(n).mat()
            if m is None:
                raise ValueError(f"{p} has no {n} matrix")
            out[k] = np.asarray(m, np.float64)
    finally:
        fs.release()
    out["t"] = out["t"].reshape(3)
    out["dist_rgb"] = out["dist_rgb"].reshape(-1)
    out["dist_ir"] = out["dist_ir"].reshape(-1)
    return out


def read_cape(path: str | os.PathLike, index: int = 0, depth_scale: float = 1000.0, with_color: bool = True) -> Frames:
    """The CAPE example frame: ``depth_{index}.png`` (mm, in the IR camera), ``rgb_{index}.png`` and
    ``calib_params.xml``.

    ``K`` is the IR intrinsics (the depth image's camera). With ``with_color`` each depth pixel gets the
    colour of its projection into the RGB camera (``X_rgb = R X_ir + t``, pinhole ``K_rgb``, nearest
    pixel, lens distortion ignored); pixels without depth or outside the RGB image get black.
    ``frames.meta["calib"]`` holds the calibration (:func:`read_cape_calibration`).
    """
    root = _need_dir(path)
    cal = read_cape_calibration(root / "calib_params.xml")
    raw = read_png16(root / f"depth_{index}.png")
    Kir = cal["K_ir"]
    K = intrinsics_matrix(Kir[0, 0], Kir[1, 1], Kir[0, 2], Kir[1, 2])
    color = None
    if with_color:
        rgb = read_color_file(root / f"rgb_{index}.png")
        z = raw.astype(np.float64) / float(depth_scale)
        H, W = z.shape
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        X = np.stack([(u - Kir[0, 2]) / Kir[0, 0] * z, (v - Kir[1, 2]) / Kir[1, 1] * z, z], -1)
        Xr = X @ cal["R"].T + cal["t"] / 1000.0
        Kr = cal["K_rgb"]
        with np.errstate(divide="ignore", invalid="ignore"):
            ur = np.rint(Kr[0, 0] * Xr[..., 0] / Xr[..., 2] + Kr[0, 2])
            vr = np.rint(Kr[1, 1] * Xr[..., 1] / Xr[..., 2] + Kr[1, 2])
        ok = (z > 0) & (Xr[..., 2] > 0) & (ur >= 0) & (ur < rgb.shape[1]) & (vr >= 0) & (vr < rgb.shape[0])
        color = np.zeros((H, W, 3), np.uint8)
        color[ok] = rgb[vr[ok].astype(np.int64), ur[ok].astype(np.int64)]
    fr = Frames.from_depth(raw, K, depth_scale=depth_scale, color=color)
    fr.meta.update(calib=cal, files=[str(root / f"depth_{index}.png")])
    return fr


# ------------------------------------------------------------------------------ dispatch
def open_dataset(name: str, /, **kw: Any):
    """Open a dataset by config name: ``"tum"`` -> :class:`~env3d_torch.data.tum.TumSequence`,
    ``"pcl"`` -> :func:`read_pcl_organized`, ``"open3d_rgbd"`` -> :func:`read_open3d_rgbd`, ``"abw"`` ->
    :func:`read_abw`, ``"cape"`` -> :func:`read_cape`. ``kw`` are the keys of ``configs/data/<name>.yaml``."""
    from .tum import TumSequence

    table = {"tum": TumSequence, "pcl": read_pcl_organized, "open3d_rgbd": read_open3d_rgbd, "abw": read_abw, "cape": read_cape}
    if name not in table:
        raise ValueError(f"name must be one of {sorted(table)}, got {name!r}")
    kw.pop("name", None)
    for k, v in list(kw.items()):  # hydra ListConfig -> list
        if v is not None and not isinstance(v, (str, int, float, bool)) and hasattr(v, "__iter__"):
            kw[k] = list(v)
    return table[name](**kw)
