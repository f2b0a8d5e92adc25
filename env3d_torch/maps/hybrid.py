"""The hybrid environment model: point map + geometric map updated together (SPEC 3)."""
from __future__ import annotations

import pathlib
from typing import Iterable

import torch
from torch import Tensor

from ..types import Segment
from .geometric_map import GeometricMap
from .point_map import PointMap

__all__ = ["HybridMap"]


class HybridMap:
    """Point map (PK) and geometric map (GK) of one run.

    Args:
        point_map: keyword arguments of :class:`PointMap` (``configs/map/default.yaml``).
        geometric_map: keyword arguments of :class:`GeometricMap`.
        carve: run :meth:`PointMap.carve` with every frame before integrating it (A4).

    Example::

        hm = HybridMap(**cfg.map)
        hm.update(frames[k], T_wc[k], segmentation.segments, timestamp)
        hm.save(out_dir)  # point_map.ply, geometric_map.json / .ply / .png
    """

    def __init__(self, point_map: dict | None = None, geometric_map: dict | None = None, carve: bool = True) -> None:
        self.pk = PointMap(**dict(point_map or {}))
        self.gk = GeometricMap(**dict(geometric_map or {}))
        self.carve = bool(carve)

    def update(self, frames, T_wc: Tensor, segments: Iterable[Segment] | None = None, timestamp: float = 0.0) -> list:
        """Carve and integrate one frame (``Frames`` with ``B == 1``, pose ``(4, 4)``) and merge its
        segments. Returns the GK ids of the segments (see :meth:`GeometricMap.insert`)."""
        from ..frames import Frames

        if not isinstance(frames, Frames):
            raise TypeError(f"frames must be Frames, got {type(frames).__name__}")
        if frames.B != 1:
            raise ValueError(f"frames must hold one frame, got a batch of {frames.B}")
        T = T_wc[0] if T_wc.dim() == 3 else T_wc
        if self.carve:
            self.pk.carve(frames.depth, frames.K, T)
        self.pk.integrate(frames, T)
        return self.gk.insert(list(segments or []), T, timestamp)

    def save(self, out_dir: str | pathlib.Path, mesh: bool = True, picture: bool = True) -> dict:
        """Write ``point_map.ply``, ``geometric_map.json`` and (optionally) ``geometric_map.ply``
        and ``geometric_map.png`` into ``out_dir``. Returns the paths."""
        out = pathlib.Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = {"point_map": self.pk.export_ply(out / "point_map.ply")}
        self.gk.to_json(out / "geometric_map.json")
        paths["geometric_map"] = out / "geometric_map.json"
        if mesh:
            paths["geometric_mesh"] = self.gk.export_mesh(out / "geometric_map.ply")
        if picture:
            paths["geometric_png"] = self.gk.render_png(out / "geometric_map.png")
        return paths

    def __repr__(self) -> str:
        return f"HybridMap({self.pk!r}, {self.gk!r})"
