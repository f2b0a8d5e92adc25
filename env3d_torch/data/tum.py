"""TUM RGB-D benchmark sequences (Sturm et al., IROS 2012) and TUM trajectory files.

A TUM-layout folder holds ``depth.txt`` (``timestamp filename`` per line, ``#`` comments), optionally
``rgb.txt`` and ``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``, camera to world), and the
image files they name (16-bit PNG depth, ``depth_scale`` raw units per metre, 5000 for TUM).

* :func:`read_file_list` and :func:`associate` follow TUM's ``associate.py`` exactly: every candidate
  pair with ``|t_a - t_b| < max_difference`` is sorted by the difference (ties by ``t_a``, then
  ``t_b``) and taken greedily, each item used at most once; the result is sorted by the first stamp.
* :class:`TumSequence` reads such a folder into batched :class:`~env3d_torch.Frames`.
* :func:`read_tum_trajectory` / :func:`write_tum_trajectory` read and write trajectory files.
"""
from __future__ import annotations

import math
import os
import pathlib
import re
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Iterator, Sequence

import numpy as np
import torch
from torch import Tensor

from ..camera import quat_to_rotmat, rotmat_to_quat
from ..frames import Frames
from .io import read_color_file, read_png16

__all__ = [
    "INTRINSICS", "resolve_intrinsics", "intrinsics_matrix", "read_file_list", "associate",
    "read_tum_trajectory", "write_tum_trajectory", "interpolate_poses", "nearest_poses", "TumSequence",
]

#: TUM camera presets ``(fx, fy, cx, cy)`` in pixels (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats).
INTRINSICS: dict[str, tuple[float, float, float, float]] = {
    "fr1": (517.3, 516.5, 318.6, 255.3),
    "fr2": (520.9, 521.0, 325.1, 249.7),
    "fr3": (535.4, 539.2, 320.1, 247.6),
    "default": (525.0, 525.0, 319.5, 239.5),
}

_FR_RE = re.compile(r"(?:freiburg|fr)[_\-]?([123])(?![0-9])")


def _detect_preset(path: pathlib.Path) -> str | None:
    """``'fr1'``/``'fr2'``/``'fr3'`` from a folder name such as ``tum_fr1_rpy`` or
    ``rgbd_dataset_freiburg2_desk``; ``None`` when the name says nothing."""
    for part in (path.name, *[p.name for p in path.parents]):
        m = _FR_RE.search(part.lower())
        if m:
            return f"fr{m.group(1)}"
    return None


def resolve_intrinsics(intrinsics: Any = None, path: str | os.PathLike | None = None) -> tuple[float, float, float, float]:
    """Turn an intrinsics spec into ``(fx, fy, cx, cy)`` pixels.

    Args:
        intrinsics: ``"fr1" | "fr2" | "fr3" | "default"``, a 4-sequence ``(fx, fy, cx, cy)`` (any
            sequence, e.g. a hydra ``ListConfig``), a ``(3, 3)`` matrix, or ``None``: the preset named
            by the folder (``fr1`` in ``tum_fr1_rpy`` or ``freiburg1``), else ``"default"``.
        path: the sequence folder (only used when ``intrinsics`` is ``None``).

    Raises:
        ValueError: unknown preset name, wrong length, non-finite or non-positive focal lengths.
    """
    if intrinsics is None:
        name = _detect_preset(pathlib.Path(path)) if path is not None else None
        return INTRINSICS[name or "default"]
    if isinstance(intrinsics, str):
        key = intrinsics.strip().lower()
        key = {"freiburg1": "fr1", "freiburg2": "fr2", "freiburg3": "fr3"}.get(key, key)
        if key not in INTRINSICS:
            raise ValueError(f"intrinsics must be one of {sorted(INTRINSICS)} or (fx, fy, cx, cy), got {intrinsics!r}")
        return INTRINSICS[key]
    try:
        if isinstance(intrinsics, Tensor):
            arr = intrinsics.detach().cpu().numpy().astype(np.float64)
        elif isinstance(intrinsics, np.ndarray):
            arr = intrinsics.astype(np.float64)
        else:  # list, tuple, hydra ListConfig, ...
            arr = np.asarray([list(r) if hasattr(r, "__iter__") and not isinstance(r, str) else r for r in intrinsics],
                             dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"intrinsics must be a preset name or (fx, fy, cx, cy), got {intrinsics!r}") from None
    if arr.shape == (3, 3):
        arr = np.array([arr[0, 0], arr[1, 1], arr[0, 2], arr[1, 2]])
    if arr.shape != (4,):
        raise ValueError(f"intrinsics must have 4 numbers (fx, fy, cx, cy), got shape {arr.shape}")
    if not np.isfinite(arr).all() or arr[0] <= 0 or arr[1] <= 0:
        raise ValueError(f"intrinsics must be finite with fx, fy > 0, got {tuple(arr.tolist())}")
    return tuple(float(x) for x in arr)  # type: ignore[return-value]


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float, dtype: torch.dtype = torch.float32) -> Tensor:
    """``(3, 3)`` matrix ``[[fx,0,cx],[0,fy,cy],[0,0,1]]``."""
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype)


# ---------------------------------------------------------------------------- lists and association
def read_file_list(path: str | os.PathLike) -> list[tuple[float, list[str]]]:
    """Parse a TUM list file (``depth.txt``, ``rgb.txt``, ``groundtruth.txt``) as ``associate.py`` does.

    Commas and tabs count as spaces, lines starting with ``#`` and lines with fewer than two fields are
    skipped; a repeated timestamp keeps its last line. Returns ``[(timestamp, [fields...]), ...]`` in
    file order of first appearance.

    Raises:
        FileNotFoundError: the file does not exist (message names the path).
        ValueError: a timestamp is not a number.
    """
    p = pathlib.Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such file: {p}")
    out: dict[float, list[str]] = {}
    for n, line in enumerate(p.read_text().replace(",", " ").replace("\t", " ").split("\n"), 1):
        if len(line) == 0 or line[0] == "#":
            continue
        fields = [v.strip() for v in line.split(" ") if v.strip() != ""]
        if len(fields) < 2:
            continue
        try:
            t = float(fields[0])
        except ValueError:
            raise ValueError(f"{p}:{n}: timestamp {fields[0]!r} is not a number") from None
        out[t] = fields[1:]
    return list(out.items())


def associate(
    first: Sequence[float] | np.ndarray | Tensor,
    second: Sequence[float] | np.ndarray | Tensor,
    max_difference: float = 0.02,
    offset: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Match two timestamp lists exactly as TUM's ``associate.py``.

    All pairs ``(a, b)`` with ``|a - (b + offset)| < max_difference`` are candidates; they are sorted by
    that difference (ties: by ``a``, then ``b``) and accepted greedily, each stamp used at most once.
    Candidates are found with a sorted search (no all-pairs matrix).

    Args:
        first: ``(N,)`` seconds.  second: ``(M,)`` seconds.
        max_difference: seconds (TUM default 0.02).  offset: seconds added to ``second``.

    Returns:
        ``(i, j)`` int64 index arrays into ``first`` / ``second``, sorted by ``first[i]``.
    """
    a = np.asarray(first.detach().cpu() if isinstance(first, Tensor) else first, dtype=np.float64).reshape(-1)
    b = np.asarray(second.detach().cpu() if isinstance(second, Tensor) else second, dtype=np.float64).reshape(-1)
    md = float(max_difference)
    if not md > 0:
        raise ValueError(f"max_difference must be > 0 seconds, got {max_difference}")
    if a.size == 0 or b.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    bo = b + float(offset)
    order = np.argsort(bo, kind="stable")
    bs = bo[order]
    lo = np.searchsorted(bs, a - md, side="left")
    hi = np.searchsorted(bs, a + md, side="right")
    cnt = hi - lo
    ia = np.repeat(np.arange(a.size), cnt)
    pos = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt) + np.repeat(lo, cnt)
    jb = order[pos]
    diff = np.abs(a[ia] - bo[jb])
    keep = diff < md
    ia, jb, diff = ia[keep], jb[keep], diff[keep]
    # associate.py sorts tuples (diff, a, b): same order here, ties broken by the stamp values
    srt = np.lexsort((b[jb], a[ia], diff))
    ia, jb = ia[srt], jb[srt]
    # greedy acceptance is inherently sequential; it runs over candidate pairs (a few per frame)
    used_a = np.zeros(a.size, bool)
    used_b = np.zeros(b.size, bool)
    mi, mj = [], []
    for i, j in zip(ia.tolist(), jb.tolist()):
        if not used_a[i] and not used_b[j]:
            used_a[i] = used_b[j] = True
            mi.append(i)
            mj.append(j)
    mi_a = np.asarray(mi, np.int64)
    mj_a = np.asarray(mj, np.int64)
    srt = np.lexsort((b[mj_a], a[mi_a]))
    return mi_a[srt], mj_a[srt]


# ---------------------------------------------------------------------------- trajectories
def _to_tensor64(x: Any, name: str) -> Tensor:
    if isinstance(x, Tensor):
        return x.to(torch.float64) if x.dtype != torch.float64 else x
    try:
        return torch.as_tensor(np.asarray(x, dtype=np.float64))
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a NumPy array or torch.Tensor, got {type(x).__name__}") from None


def read_tum_trajectory(path: str | os.PathLike) -> tuple[Tensor, Tensor]:
    """Read ``timestamp tx ty tz qx qy qz qw`` lines (camera to world).

    Returns:
        ``(timestamps (N,) float64 seconds, T_wc (N, 4, 4) float64)``, in file order.

    Raises:
        FileNotFoundError: missing file.  ValueError: a line without 8 numbers or a zero quaternion.
    """
    rows = read_file_list(path)
    if not rows:
        return torch.zeros(0, dtype=torch.float64), torch.zeros(0, 4, 4, dtype=torch.float64)
    ts = torch.tensor([t for t, _ in rows], dtype=torch.float64)
    try:
        vals = torch.tensor([[float(v) for v in f[:7]] for _, f in rows], dtype=torch.float64)
    except ValueError as e:
        raise ValueError(f"{path}: bad trajectory line ({e})") from None
    if vals.shape[1] != 7 or any(len(f) < 7 for _, f in rows):
        raise ValueError(f"{path}: trajectory lines need 8 numbers: timestamp tx ty tz qx qy qz qw")
    try:
        R = quat_to_rotmat(vals[:, 3:])
    except ValueError:
        raise ValueError(f"{path}: trajectory contains a zero quaternion") from None
    T = torch.zeros(len(rows), 4, 4, dtype=torch.float64)
    T[:, :3, :3] = R
    T[:, :3, 3] = vals[:, :3]
    T[:, 3, 3] = 1
    return ts, T


def write_tum_trajectory(path: str | os.PathLike, timestamps: Any, T_wc: Any) -> pathlib.Path:
    """Write poses ``T_wc (N, 4, 4)`` (camera to world) with ``timestamps (N,)`` seconds as a TUM file.

    Timestamps get 6 decimals, translations and quaternions (``qw >= 0``) 9. Returns the path.

    Raises:
        ValueError: shapes disagree or values are not finite.
    """
    ts = _to_tensor64(timestamps, "timestamps").detach().reshape(-1)
    T = _to_tensor64(T_wc, "T_wc").detach()
    if T.dim() != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_wc must have shape (N, 4, 4), got {tuple(T.shape)}")
    if T.shape[0] != ts.shape[0]:
        raise ValueError(f"timestamps has {ts.shape[0]} entries but T_wc has {T.shape[0]} poses")
    if not (torch.isfinite(T).all() and torch.isfinite(ts).all()):
        raise ValueError("T_wc and timestamps must be finite")
    q = rotmat_to_quat(T[:, :3, :3]) if T.shape[0] else torch.zeros(0, 4, dtype=torch.float64)
    rows = torch.cat([T[:, :3, 3], q], 1).cpu().numpy()
    p = pathlib.Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with open(p, "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for t, r in zip(ts.cpu().numpy().tolist(), rows):
            f.write(f"{t:.6f} " + " ".join(f"{x:.9f}" for x in r) + "\n")
    return p


def nearest_poses(ts: Tensor, gt_ts: Tensor, gt_T: Tensor) -> tuple[Tensor, Tensor]:
    """Pose of the nearest ground-truth stamp for every ``ts`` (ties: the later stamp, as the
    checks' ``interp_pose``).

    Returns ``(T (N, 4, 4), |dt| (N,))`` float64."""
    order = torch.argsort(gt_ts)
    g = gt_ts[order]
    i = torch.searchsorted(g, ts).clamp(1, max(g.numel() - 1, 1)) if g.numel() > 1 else torch.zeros_like(ts, dtype=torch.long)
    if g.numel() > 1:
        left = (ts - g[i - 1]).abs() < (g[i] - ts).abs()
        i = torch.where(left, i - 1, i)
    idx = order[i]
    return gt_T[idx], (gt_ts[idx] - ts).abs()


def interpolate_poses(ts: Tensor, gt_ts: Tensor, gt_T: Tensor) -> tuple[Tensor, Tensor]:
    """Ground truth at ``ts`` by linear interpolation of translation and slerp of rotation between the
    two bracketing stamps (clamped to the ends outside the ground-truth time span).

    Returns ``(T (N, 4, 4), dt (N,))`` float64, ``dt`` = distance to the nearer bracketing stamp."""
    order = torch.argsort(gt_ts)
    g, T = gt_ts[order], gt_T[order]
    if g.numel() == 1:
        return T.expand(ts.numel(), 4, 4).clone(), (g - ts).abs()
    j = torch.searchsorted(g, ts).clamp(1, g.numel() - 1)
    i = j - 1
    span = (g[j] - g[i]).clamp_min(1e-12)
    s = ((ts - g[i]) / span).clamp(0, 1)
    t = T[i, :3, 3] * (1 - s)[:, None] + T[j, :3, 3] * s[:, None]
    q0 = rotmat_to_quat(T[i, :3, :3])
    q1 = rotmat_to_quat(T[j, :3, :3])
    dot = (q0 * q1).sum(-1)
    q1 = torch.where(dot[:, None] < 0, -q1, q1)
    dot = dot.abs().clamp(max=1.0)
    om = torch.acos(dot)
    so = torch.sin(om)
    small = so < 1e-9
    w0 = torch.where(small, 1 - s, torch.sin((1 - s) * om) / torch.where(small, torch.ones_like(so), so))
    w1 = torch.where(small, s, torch.sin(s * om) / torch.where(small, torch.ones_like(so), so))
    q = w0[:, None] * q0 + w1[:, None] * q1
    out = torch.zeros(ts.numel(), 4, 4, dtype=torch.float64)
    out[:, :3, :3] = quat_to_rotmat(q)
    out[:, :3, 3] = t
    out[:, 3, 3] = 1
    dt = torch.minimum((ts - g[i]).abs(), (g[j] - ts).abs())
    return out, dt


# ---------------------------------------------------------------------------- the sequence
_ASSOC_NAMES = ("associations.txt", "association.txt", "associate.txt", "assoc.txt")


def _association_file(root: pathlib.Path) -> pathlib.Path | None:
    for n in _ASSOC_NAMES:
        if (root / n).is_file():
            return root / n
    return None


def _read_association_file(p: pathlib.Path) -> tuple[np.ndarray, list, np.ndarray, list]:
    """``t_a file_a t_b file_b`` lines (associate.py output). The depth pair is the one whose file
    names contain ``depth`` (else the second pair, the usual ``rgb depth`` order). Returns depth stamps,
    depth files, colour stamps, colour files (sorted by depth stamp)."""
    rows = []
    for n, line in enumerate(p.read_text().replace(",", " ").replace("\t", " ").split("\n"), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        f = line.split()
        if len(f) < 4:
            raise ValueError(f"{p}:{n}: association lines need 4 fields 't_a file_a t_b file_b'")
        try:
            rows.append((float(f[0]), f[1], float(f[2]), f[3]))
        except ValueError:
            raise ValueError(f"{p}:{n}: timestamp is not a number") from None
    if not rows:
        return np.zeros(0), [], np.zeros(0), []
    first_is_depth = "depth" in rows[0][1].lower() and "depth" not in rows[0][3].lower()
    d = [(r[0], r[1], r[2], r[3]) if first_is_depth else (r[2], r[3], r[0], r[1]) for r in rows]
    d.sort(key=lambda r: r[0])
    root = p.parent
    return (np.array([r[0] for r in d], np.float64), [root / r[1] for r in d],
            np.array([r[2] for r in d], np.float64), [root / r[3] for r in d])


def frames_from_raw(depth: np.ndarray, K: Tensor, depth_scale: float, color: np.ndarray | None = None,
                    timestamps: Tensor | None = None) -> Frames:
    """Batch of raw integer depth ``(B, H, W)`` (sensor units, ``0`` = missing) and optional uint8 RGB
    ``(B, H, W, 3)`` -> :class:`Frames` (float32 metres, colour in ``[0, 1]``).

    Same values as ``Frames.from_depth(depth, K, depth_scale, color=...)``; integer depth cannot hold
    NaN or inf, so the conversion runs in NumPy without the float sanitising pass (several times
    faster on 640x480 batches)."""
    if not np.issubdtype(depth.dtype, np.integer) or depth.ndim != 3:
        raise ValueError(f"depth must be an integer (B, H, W) array, got {depth.dtype} {depth.shape}")
    d = depth.astype(np.float32)
    np.maximum(d, 0, out=d)
    d /= np.float32(depth_scale)
    dt = torch.from_numpy(d)[:, None]
    B = dt.shape[0]
    col = None
    if color is not None:
        c = color.astype(np.float32)
        c /= np.float32(255.0)
        col = torch.from_numpy(c).permute(0, 3, 1, 2).contiguous()
    Kb = K.to(torch.float32)[None].expand(B, 3, 3).clone()
    return Frames(depth=dt, K=Kb, valid=dt > 0, color=col, timestamps=timestamps)



class TumSequence:
    """A TUM-layout RGB-D folder as batches of :class:`~env3d_torch.Frames`.

    Args:
        path: folder with ``depth.txt`` (and ``rgb.txt`` for colour, ``groundtruth.txt`` for poses); a
            folder without ``depth.txt`` but with an ``associations.txt`` (``t_rgb rgb/.. t_depth depth/..``,
            associate.py output, e.g. ICL-NUIM) uses those pairs.
        depth_scale: raw depth units per metre (TUM: 5000).
        intrinsics: ``"fr1" | "fr2" | "fr3" | "default"``, ``(fx, fy, cx, cy)`` pixels, or ``None``:
            the preset named by the folder (``fr1`` in ``tum_fr1_rpy``, ``freiburg2`` ...), else
            ``"default"`` (525, 525, 319.5, 239.5).
        max_difference: seconds; association tolerance for depth-colour pairs (TUM default 0.02).
        max_frames: keep only the first this many (associated) depth frames; ``None`` = all.
        with_color: load colour; only depth frames with an associated ``rgb.txt`` entry are kept.
        gt_mode: ``"nearest"`` (pose of the nearest ground-truth stamp) or ``"interpolate"`` (linear /
            slerp between the bracketing stamps).
        invalid_value: raw depth value that means "missing" besides 0 (``None``: only 0).

    Attributes:
        timestamps: ``(N,)`` float64 seconds of the depth frames.
        depth_files, color_files: absolute paths (``color_files`` is ``None`` without colour).
        gt_poses: ``(N, 4, 4)`` float64 camera to world, or ``None`` without ``groundtruth.txt``.
        gt_dt: ``(N,)`` float64 seconds from each frame to the ground-truth stamp used (or ``None``).
        K: ``(3, 3)`` float32 intrinsics; ``fx, fy, cx, cy`` as :attr:`intrinsics`.

    Raises:
        FileNotFoundError: missing folder / ``depth.txt`` / ``rgb.txt`` (with colour) / image file.
        ValueError: bad ``intrinsics``, ``depth_scale``, ``max_difference``, ``max_frames`` or ``gt_mode``.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        depth_scale: float = 5000.0,
        intrinsics: Any = None,
        max_difference: float = 0.02,
        max_frames: int | None = None,
        with_color: bool = False,
        gt_mode: str = "nearest",
        invalid_value: float | None = None,
    ) -> None:
        if path is None:
            raise TypeError("path must name a TUM-layout folder, got None")
        root = pathlib.Path(os.fspath(path)).expanduser()
        if not root.is_dir():
            raise FileNotFoundError(f"no such folder: {root}")
        ds = float(depth_scale)
        if not (ds > 0 and math.isfinite(ds)):
            raise ValueError(f"depth_scale must be a positive finite number (raw units per metre), got {depth_scale}")
        md = float(max_difference)
        if not (md > 0 and math.isfinite(md)):
            raise ValueError(f"max_difference must be > 0 seconds, got {max_difference}")
        if max_frames is not None:
            if isinstance(max_frames, bool) or int(max_frames) != max_frames or int(max_frames) < 1:
                raise ValueError(f"max_frames must be a positive int or None, got {max_frames!r}")
            max_frames = int(max_frames)
        if gt_mode not in ("nearest", "interpolate"):
            raise ValueError(f"gt_mode must be 'nearest' or 'interpolate', got {gt_mode!r}")
        self.path = root.resolve()
        self.depth_scale = ds
        self.intrinsics = resolve_intrinsics(intrinsics, self.path)
        self.max_difference = md
        self.max_frames = max_frames
        self.with_color = bool(with_color)
        self.gt_mode = gt_mode
        self.invalid_value = None if invalid_value is None else float(invalid_value)
        self.K = intrinsics_matrix(*self.intrinsics)

        c_files = None
        if not (self.path / "depth.txt").is_file() and _association_file(self.path) is not None:
            # no depth.txt but an associate.py output (e.g. ICL-NUIM's associations.txt): use its pairs
            d_ts, d_files, c_ts_a, c_files_a = _read_association_file(_association_file(self.path))
            if self.with_color:
                c_files = c_files_a
                self.color_timestamps = torch.as_tensor(c_ts_a)
        else:
            dl = read_file_list(self.path / "depth.txt")
            d_ts = np.array([t for t, _ in dl], np.float64)
            d_files = [self.path / f[0] for _, f in dl]
            # keep file order sorted by time (TUM lists are already sorted)
            o = np.argsort(d_ts, kind="stable")
            d_ts, d_files = d_ts[o], [d_files[k] for k in o]
            if self.with_color:
                cl = read_file_list(self.path / "rgb.txt")
                c_ts = np.array([t for t, _ in cl], np.float64)
                i, j = associate(d_ts, c_ts, md)
                c_files = [self.path / cl[k][1][0] for k in j.tolist()]
                d_ts, d_files = d_ts[i], [d_files[k] for k in i.tolist()]
                self.color_timestamps = torch.as_tensor(c_ts[j])
        if max_frames is not None:
            d_ts, d_files = d_ts[:max_frames], d_files[:max_frames]
            c_files = c_files[:max_frames] if c_files is not None else None
            if self.with_color:
                self.color_timestamps = self.color_timestamps[:max_frames]
        self.timestamps = torch.as_tensor(d_ts)
        self.depth_files = d_files
        self.color_files = c_files

        self.gt_timestamps: Tensor | None = None
        self.gt_T_wc: Tensor | None = None
        self.gt_poses: Tensor | None = None
        self.gt_dt: Tensor | None = None
        gt = self.path / "groundtruth.txt"
        if gt.is_file():
            g_ts, g_T = read_tum_trajectory(gt)
            if g_ts.numel():
                self.gt_timestamps, self.gt_T_wc = g_ts, g_T
                f = nearest_poses if gt_mode == "nearest" else interpolate_poses
                self.gt_poses, self.gt_dt = f(self.timestamps, g_ts, g_T) if len(self) else (
                    torch.zeros(0, 4, 4, dtype=torch.float64), torch.zeros(0, dtype=torch.float64))

    # ------------------------------------------------------------------ access
    def __len__(self) -> int:
        return len(self.depth_files)

    def __repr__(self) -> str:
        fx, fy, cx, cy = self.intrinsics
        return (f"TumSequence({self.path.name!r}, frames={len(self)}, depth_scale={self.depth_scale:g}, "
                f"K=({fx:g}, {fy:g}, {cx:g}, {cy:g}), color={self.with_color}, gt={self.gt_poses is not None})")

    def _load(self, idx: list[int]) -> Frames:
        def depth(k: int) -> np.ndarray:
            d = read_png16(self.depth_files[k])
            if self.invalid_value is not None:
                d = np.where(d == self.invalid_value, 0, d).astype(d.dtype)
            return d

        workers = min(4, os.cpu_count() or 1, len(idx))
        if workers > 1:  # PNG decoding releases the GIL
            with ThreadPoolExecutor(workers) as ex:
                deps = list(ex.map(depth, idx))
                cols = list(ex.map(lambda k: read_color_file(self.color_files[k]), idx)) if self.color_files else None
        else:
            deps = [depth(k) for k in idx]
            cols = [read_color_file(self.color_files[k]) for k in idx] if self.color_files else None
        shapes = {d.shape for d in deps}
        if len(shapes) != 1:
            raise ValueError(f"depth images of {self.path} differ in size: {sorted(shapes)}")
        D = np.stack(deps)
        if not np.issubdtype(D.dtype, np.integer):
            raise ValueError(f"{self.path}: depth PNGs must be integer images, got {D.dtype}")
        C = None
        if cols is not None:
            if {c.shape[:2] for c in cols} != {D.shape[1:]}:
                raise ValueError(f"{self.path}: colour and depth images differ in size")
            C = np.stack(cols)
        fr = frames_from_raw(D, self.K, self.depth_scale, C, self.timestamps.index_select(0, torch.as_tensor(idx)))
        fr.meta.update(sequence=self.path.name, indices=list(idx))
        return fr

    def frames(self, start: int = 0, stop: int | None = None, step: int = 1, device: Any = None) -> Frames:
        """Frames ``start:stop:step`` as one batch (``depth (B,1,H,W)`` metres, ``K (B,3,3)``, timestamps,
        colour if ``with_color``) on ``device`` (default CPU). Raises ValueError for an empty selection."""
        idx = list(range(len(self)))[slice(start, stop, step)]
        if not idx:
            raise ValueError(f"frames({start}, {stop}, {step}) selects no frames of {len(self)}")
        fr = self._load(idx)
        return fr if device is None else fr.to(device)

    def __getitem__(self, i: int) -> Frames:
        """One frame as a batch of 1."""
        n = len(self)
        if not isinstance(i, (int, np.integer)) or isinstance(i, bool):
            raise TypeError(f"index must be an int, got {type(i).__name__}")
        if not -n <= i < n:
            raise IndexError(f"frame index {i} out of range for {n} frames")
        return self._load([int(i) % n])

    def batches(self, batch_size: int, start: int = 0, stop: int | None = None, step: int = 1,
                device: Any = None) -> Iterator[Frames]:
        """Yield consecutive batches of up to ``batch_size`` frames of ``start:stop:step`` (on ``device``)."""
        if isinstance(batch_size, bool) or int(batch_size) != batch_size or batch_size < 1:
            raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
        idx = list(range(len(self)))[slice(start, stop, step)]
        for s in range(0, len(idx), int(batch_size)):
            fr = self._load(idx[s:s + int(batch_size)])
            yield fr if device is None else fr.to(device)

    def __iter__(self) -> Iterator[Frames]:
        return self.batches(1)

    def gt_relative(self, delta: int = 1) -> Tensor | None:
        """Ground-truth relative transforms ``T_{k,k+delta} = T_wc[k]^-1 T_wc[k+delta]`` ``(N-delta, 4, 4)``
        (maps frame ``k+delta`` into frame ``k``, as registration returns ``T_ab``), or ``None``."""
        if self.gt_poses is None:
            return None
        P = self.gt_poses
        return torch.linalg.inv(P[:-delta]) @ P[delta:] if len(P) > delta else torch.zeros(0, 4, 4, dtype=torch.float64)
