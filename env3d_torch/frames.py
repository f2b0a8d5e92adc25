"""Batch container for depth frames.

A :class:`Frames` holds ``B`` depth images of one size with their intrinsics and optional
colour, amplitude, pose guess and timestamps. It is the one place where raw data enters the
library: integer depth is scaled to metres, and NaN / inf / negative depth become invalid (0).
"""
from __future__ import annotations

import pathlib
from dataclasses import dataclass, field, replace
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor

from ._checks import check_shape

__all__ = ["Frames"]


def _as_tensor(x: Any, name: str, device=None) -> Tensor:
    if isinstance(x, Tensor):
        return x if device is None else x.to(device)
    if isinstance(x, np.ndarray):
        if x.dtype == np.uint16:
            x = x.astype(np.int32)
        return torch.from_numpy(np.ascontiguousarray(x)).to(device) if device else torch.from_numpy(np.ascontiguousarray(x))
    if isinstance(x, (list, tuple, float, int)):
        return torch.as_tensor(np.asarray(x), device=device)
    raise TypeError(f"{name} must be a NumPy array or torch.Tensor, got {type(x).__name__}")


def _is_integer(x: Any) -> bool:
    if isinstance(x, np.ndarray):
        return np.issubdtype(x.dtype, np.integer)
    if isinstance(x, Tensor):
        return not x.is_floating_point() and not x.is_complex() and x.dtype != torch.bool
    return False


def _float_dtype(x: Any) -> torch.dtype:
    if isinstance(x, Tensor) and x.is_floating_point():
        return x.dtype
    if isinstance(x, np.ndarray) and x.dtype == np.float64:
        return torch.float64
    return torch.float32


def _batch_images(x: Tensor, name: str, channels: int) -> Tensor:
    """Bring ``(H,W)``, ``(B,H,W)``, ``(B,C,H,W)`` (and ``(H,W,C)``/``(B,H,W,C)`` for C=3) to ``(B,C,H,W)``."""
    if channels == 1:
        if x.dim() == 2:
            return x[None, None]
        if x.dim() == 3:
            return x[:, None]
        if x.dim() == 4 and x.shape[1] == 1:
            return x
        raise ValueError(f"{name} must have shape (H,W), (B,H,W) or (B,1,H,W), got {tuple(x.shape)}")
    if x.dim() == 3:
        x = x[None]
    if x.dim() != 4:
        raise ValueError(f"{name} must have shape (B,{channels},H,W) or (B,H,W,{channels}), got {tuple(x.shape)}")
    if x.shape[1] == channels:
        return x
    if x.shape[-1] == channels:
        return x.permute(0, 3, 1, 2)
    raise ValueError(f"{name} must have shape (B,{channels},H,W) or (B,H,W,{channels}), got {tuple(x.shape)}")


def _sanitize_depth(depth: Tensor) -> tuple[Tensor, Tensor]:
    """NaN, +-inf and negative values -> 0 (invalid), in one pass. Keeps the autograd graph.

    Returns the depth and its validity mask ``depth > 0`` (NaN compares false)."""
    ok = (depth > 0) & (depth < float("inf"))
    return torch.where(ok, depth, torch.zeros((), dtype=depth.dtype, device=depth.device)), ok


@dataclass
class Frames:
    """A batch of ``B`` depth frames of size ``H x W``.

    Attributes:
        depth: ``(B, 1, H, W)`` float, metres; ``0`` = invalid.
        K: ``(B, 3, 3)`` intrinsics ``[[fx,0,cx],[0,fy,cy],[0,0,1]]`` (pixel centres at integers).
        valid: ``(B, 1, H, W)`` bool, ``depth > 0``.
        color: optional ``(B, 3, H, W)`` float RGB in ``[0, 1]``.
        amplitude: optional ``(B, 1, H, W)`` float (ToF amplitude, arbitrary units).
        pose_guess: optional ``(B, 4, 4)`` camera-to-world guess (e.g. robot odometry).
        timestamps: optional ``(B,)`` float64 seconds.
    """

    depth: Tensor
    K: Tensor
    valid: Tensor
    color: Tensor | None = None
    amplitude: Tensor | None = None
    pose_guess: Tensor | None = None
    timestamps: Tensor | None = None
    meta: dict = field(default_factory=dict)

    # ------------------------------------------------------------------ checks
    def __post_init__(self) -> None:
        d = self.depth
        if not isinstance(d, Tensor):
            raise TypeError(f"depth must be a torch.Tensor, got {type(d).__name__}")
        if not d.is_floating_point():
            raise TypeError(f"depth must be a floating point tensor (metres), got {d.dtype}")
        check_shape(d, "depth", (None, 1, None, None))
        B, _, H, W = d.shape
        if not isinstance(self.K, Tensor):
            raise TypeError(f"K must be a torch.Tensor, got {type(self.K).__name__}")
        check_shape(self.K, "K", (None, 3, 3))
        if self.K.shape[0] != B:
            raise ValueError(f"K has batch size {self.K.shape[0]} but depth has {B}")
        if not torch.isfinite(self.K).all():
            raise ValueError("K must be finite (got NaN or inf intrinsics)")
        if (self.K[:, 0, 0] <= 0).any() or (self.K[:, 1, 1] <= 0).any():
            raise ValueError("K must have positive focal lengths fx, fy")
        check_shape(self.valid, "valid", (B, 1, H, W))
        if self.valid.dtype != torch.bool:
            raise TypeError(f"valid must be a bool tensor, got {self.valid.dtype}")
        if self.color is not None:
            check_shape(self.color, "color", (B, 3, H, W))
        if self.amplitude is not None:
            check_shape(self.amplitude, "amplitude", (B, 1, H, W))
        if self.pose_guess is not None:
            check_shape(self.pose_guess, "pose_guess", (B, 4, 4))
        if self.timestamps is not None:
            check_shape(self.timestamps, "timestamps", (B,))

    # ------------------------------------------------------------ constructors
    @classmethod
    def from_depth(
        cls,
        depth: Any,
        K: Any,
        depth_scale: float | None = None,
        color: Any = None,
        amplitude: Any = None,
        pose_guess: Any = None,
        timestamps: Any = None,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> "Frames":
        """Build frames from depth images.

        Args:
            depth: ``(H,W)``, ``(B,H,W)`` or ``(B,1,H,W)`` NumPy array or tensor. Integer arrays
                (e.g. uint16 sensor values) need ``depth_scale`` (units per metre: TUM 5000,
                Kinect/Open3D files 1000); float arrays are metres unless ``depth_scale`` is given.
                A float tensor that requires grad keeps its graph.
            K: ``(3,3)`` or ``(B,3,3)`` intrinsics.
            depth_scale: raw units per metre; depth is divided by it.
            color: optional ``(B,3,H,W)``/``(B,H,W,3)``/``(H,W,3)``; uint8 is scaled to ``[0,1]``.
            amplitude: optional ``(H,W)``/``(B,H,W)``/``(B,1,H,W)``.
            pose_guess: optional ``(4,4)`` or ``(B,4,4)`` camera-to-world guess.
            timestamps: optional ``(B,)`` seconds.
            dtype: float dtype of the result (default: float64 input stays float64, else float32).
            device: target device (default: the input's).

        Raises:
            TypeError: non-array input, or integer depth without ``depth_scale``.
            ValueError: wrong shapes, mismatched batch sizes, non-finite or non-positive intrinsics,
                non-positive ``depth_scale``.
        """
        if depth is None:
            raise TypeError("depth must be a NumPy array or torch.Tensor, got None")
        is_int = _is_integer(depth)
        if isinstance(depth, (np.ndarray, Tensor)) and not is_int:
            kind = depth.dtype
            if (isinstance(depth, np.ndarray) and not np.issubdtype(kind, np.floating)) or (
                isinstance(depth, Tensor) and not depth.is_floating_point()
            ):
                raise TypeError(f"depth must be an integer or float array, got dtype {kind}")
        if is_int and depth_scale is None:
            raise TypeError("depth is an integer array: pass depth_scale (raw units per metre, e.g. 5000 for TUM)")
        if depth_scale is not None and not (float(depth_scale) > 0 and np.isfinite(float(depth_scale))):
            raise ValueError(f"depth_scale must be a positive finite number, got {depth_scale}")
        fdt = dtype or _float_dtype(depth)
        d = _as_tensor(depth, "depth", device)
        dev = d.device
        d = d.to(fdt)
        d = _batch_images(d, "depth", 1)
        if depth_scale is not None:
            d = d / float(depth_scale)
        if is_int:  # integers cannot be NaN/inf: only negative values need clearing
            d = d.clamp_min(0)
            valid = d > 0
        else:
            d, valid = _sanitize_depth(d)
        B = d.shape[0]

        Kt = _as_tensor(K, "K", dev).to(dev)
        if not Kt.is_floating_point():
            Kt = Kt.to(fdt)
        Kt = Kt.to(fdt)
        if Kt.dim() == 2:
            check_shape(Kt, "K", (3, 3))
            Kt = Kt[None].expand(B, 3, 3).clone() if not Kt.requires_grad else Kt[None].expand(B, 3, 3)
        elif Kt.dim() == 3:
            check_shape(Kt, "K", (None, 3, 3))
            if Kt.shape[0] != B:
                if Kt.shape[0] == 1:
                    Kt = Kt.expand(B, 3, 3)
                else:
                    raise ValueError(f"K has batch size {Kt.shape[0]} but depth has {B}")
        else:
            raise ValueError(f"K must have shape (3,3) or (B,3,3), got {tuple(Kt.shape)}")

        col = None
        if color is not None:
            col_is_uint8 = (isinstance(color, np.ndarray) and color.dtype == np.uint8) or (
                isinstance(color, Tensor) and color.dtype == torch.uint8
            )
            c = _as_tensor(color, "color", dev)
            c = _batch_images(c.to(fdt), "color", 3)
            if col_is_uint8:
                c = c / 255.0
            if c.shape[0] != B:
                raise ValueError(f"color has batch size {c.shape[0]} but depth has {B}")
            col = c
        amp = None
        if amplitude is not None:
            a = _batch_images(_as_tensor(amplitude, "amplitude", dev).to(fdt), "amplitude", 1)
            if a.shape[0] != B:
                raise ValueError(f"amplitude has batch size {a.shape[0]} but depth has {B}")
            amp = torch.nan_to_num(a, nan=0.0, posinf=0.0, neginf=0.0)
        pg = None
        if pose_guess is not None:
            p = _as_tensor(pose_guess, "pose_guess", dev).to(fdt)
            if p.dim() == 2:
                p = p[None].expand(B, 4, 4)
            if p.dim() != 3 or p.shape[0] != B or p.shape[1:] != (4, 4):
                raise ValueError(f"pose_guess must have shape (4,4) or ({B},4,4), got {tuple(p.shape)}")
            if not torch.isfinite(p).all():
                raise ValueError("pose_guess must be finite")
            pg = p
        ts = None
        if timestamps is not None:
            t = _as_tensor(timestamps, "timestamps", dev).to(torch.float64).reshape(-1)
            if t.shape[0] != B:
                raise ValueError(f"timestamps has {t.shape[0]} entries but depth has batch size {B}")
            ts = t
        return cls(depth=d, K=Kt, valid=valid, color=col, amplitude=amp, pose_guess=pg, timestamps=ts)

    @classmethod
    def from_uint16(cls, depth: Any, K: Any, depth_scale: float, **kw) -> "Frames":
        """Sensor ``uint16`` depth (``(H,W)`` or ``(B,H,W)``) divided by ``depth_scale`` (units / m)."""
        if depth_scale is None:
            raise TypeError("depth_scale is required for uint16 depth")
        return cls.from_depth(depth, K, depth_scale=depth_scale, **kw)

    @classmethod
    def from_float(cls, depth: Any, K: Any, **kw) -> "Frames":
        """Float depth in metres (``(H,W)``, ``(B,H,W)`` or ``(B,1,H,W)``)."""
        if _is_integer(depth):
            raise TypeError("from_float expects float depth in metres; use from_uint16 for integer depth")
        return cls.from_depth(depth, K, **kw)

    @classmethod
    def from_files(
        cls,
        paths: str | pathlib.Path | Sequence[str | pathlib.Path],
        K: Any,
        depth_scale: float | None = None,
        color_paths: Sequence[str | pathlib.Path] | None = None,
        **kw,
    ) -> "Frames":
        """Load depth files into one batch: 16-bit PNG (needs ``depth_scale``), ``.npy`` (metres
        unless integer) or organized ``.pcd`` (z channel, metres; colour from its rgb field)."""
        from .data.io import read_depth_file, read_color_file

        if isinstance(paths, (str, pathlib.Path)):
            paths = [paths]
        if len(paths) == 0:
            raise ValueError("paths must name at least one file")
        deps, cols = [], []
        for p in paths:
            d, c = read_depth_file(p)
            deps.append(d)
            cols.append(c)
        arrays = [d for d in deps]
        shapes = {a.shape for a in arrays}
        if len(shapes) != 1:
            raise ValueError(f"all depth files must have the same size, got {sorted(shapes)}")
        ints = {np.issubdtype(a.dtype, np.integer) for a in arrays}
        if len(ints) != 1:
            raise ValueError("paths mix integer (PNG) and float (PCD/NPY) depth files")
        depth = np.stack(arrays)
        color = kw.pop("color", None)
        if color_paths is not None:
            color = np.stack([read_color_file(p) for p in color_paths])
        elif color is None and all(c is not None for c in cols):
            color = np.stack(cols)
        return cls.from_depth(depth, K, depth_scale=depth_scale if ints == {True} else depth_scale, color=color, **kw)

    # --------------------------------------------------------------- accessors
    @property
    def batch_size(self) -> int:
        return self.depth.shape[0]

    @property
    def B(self) -> int:
        return self.depth.shape[0]

    @property
    def H(self) -> int:
        return self.depth.shape[2]

    @property
    def W(self) -> int:
        return self.depth.shape[3]

    @property
    def device(self) -> torch.device:
        return self.depth.device

    @property
    def dtype(self) -> torch.dtype:
        return self.depth.dtype

    def __len__(self) -> int:
        return self.depth.shape[0]

    def _map(self, f) -> "Frames":
        def g(x):
            return None if x is None else f(x)

        return Frames(
            depth=f(self.depth),
            K=f(self.K),
            valid=f(self.valid),
            color=g(self.color),
            amplitude=g(self.amplitude),
            pose_guess=g(self.pose_guess),
            timestamps=g(self.timestamps),
            meta=dict(self.meta),
        )

    def __getitem__(self, idx: int | slice | Tensor | Sequence[int]) -> "Frames":
        """Select frames; an int keeps the batch dimension (``frames[0]`` has ``B == 1``)."""
        if isinstance(idx, int):
            if not -self.B <= idx < self.B:
                raise IndexError(f"frame index {idx} out of range for batch of {self.B}")
            idx = slice(idx % self.B, idx % self.B + 1)
        return self._map(lambda x: x[idx])

    def to(self, device=None, dtype: torch.dtype | None = None) -> "Frames":
        def f(x):
            if x.is_floating_point() and dtype is not None and x is not self.timestamps:
                return x.to(device=device, dtype=dtype)
            return x.to(device=device)

        out = self._map(f)
        if self.timestamps is not None:
            out.timestamps = self.timestamps.to(device=device)
        return out

    def with_depth(self, depth: Tensor) -> "Frames":
        """Same frames with a new ``(B,1,H,W)`` depth (e.g. filtered); ``valid`` is recomputed."""
        if not isinstance(depth, Tensor):
            raise TypeError(f"depth must be a torch.Tensor, got {type(depth).__name__}")
        check_shape(depth, "depth", tuple(self.depth.shape))
        return replace(self, depth=depth, valid=depth > 0)

    def detach(self) -> "Frames":
        return self._map(lambda x: x.detach())

    @staticmethod
    def cat(frames: Sequence["Frames"]) -> "Frames":
        """Concatenate batches of the same image size."""
        if not frames:
            raise ValueError("frames must not be empty")

        def cat_opt(name):
            xs = [getattr(f, name) for f in frames]
            if all(x is None for x in xs):
                return None
            if any(x is None for x in xs):
                raise ValueError(f"cannot concatenate frames where only some have {name}")
            return torch.cat(xs)

        return Frames(
            depth=torch.cat([f.depth for f in frames]),
            K=torch.cat([f.K for f in frames]),
            valid=torch.cat([f.valid for f in frames]),
            color=cat_opt("color"),
            amplitude=cat_opt("amplitude"),
            pose_guess=cat_opt("pose_guess"),
            timestamps=cat_opt("timestamps"),
        )

    def __repr__(self) -> str:
        extra = [n for n in ("color", "amplitude", "pose_guess", "timestamps") if getattr(self, n) is not None]
        return (
            f"Frames(B={self.B}, H={self.H}, W={self.W}, dtype={self.dtype}, device={self.device}, "
            f"valid={float(self.valid.float().mean()):.1%}{', ' + ', '.join(extra) if extra else ''})"
        )
