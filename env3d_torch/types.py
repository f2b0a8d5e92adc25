"""Shared small types: the surface-class enum."""
from __future__ import annotations

from enum import IntEnum


class SurfaceClass(IntEnum):
    """Surface classes shared by point classification, segmentation and maps.

    ``str(SurfaceClass.CYLINDER) == "cylinder"`` (lower-case name), so records print readably.
    """

    PLANE = 0
    CYLINDER = 1
    SPHERE = 2
    EDGE = 3
    CORNER = 4
    OTHER = 5

    def __str__(self) -> str:  # IntEnum would print the number on Python >= 3.11
        return self.name.lower()

    @classmethod
    def parse(cls, value: "SurfaceClass | int | str") -> "SurfaceClass":
        if isinstance(value, str):
            try:
                return cls[value.upper()]
            except KeyError as e:
                raise ValueError(f"unknown surface class {value!r}; one of {[c.name.lower() for c in cls]}") from e
        return cls(int(value))


# --------------------------------------------------------------------------- segmentation records
from dataclasses import dataclass, field  # noqa: E402
from typing import Any  # noqa: E402


@dataclass
class Segment:
    """One segment of one frame (public record of :func:`env3d_torch.segment`).

    All geometry is in the camera frame of that frame, metres.

    Attributes:
        id: its value in the frame's label image.
        cls: :class:`SurfaceClass` (PLANE, CYLINDER or OTHER for segments).
        n_pixels: pixel count.
        centroid: ``(3,)`` tensor.
        params: planes ``{"normal": (3,), "d": ()}`` with ``normal . x + d = 0`` and the normal
            towards the camera; cylinders ``{"axis": (3,) unit, "origin": (3,) point on the axis,
            "radius": (), "height": (2,) min/max of (x - origin) . axis}``. Tensors (they keep the
            autograd graph when the depth required grad).
        hull: ``(N, 3)`` outer contour polygon (metres, camera frame) lifted onto the primitive
            (planes and cylinders: the vertices' rays intersected with it; an "other" segment's
            vertices are points of its own pixels), or ``None``.
        holes: list of ``(M, 3)`` hole polygons.
        color: ``(3,)`` RGB in ``[0,1]`` (dominant hue), or ``None`` without colour.
        extra: free-form diagnostics (eigenvalue ratios, fit residuals, ...).
    """

    id: int
    cls: SurfaceClass
    n_pixels: int
    centroid: Any
    params: dict
    hull: Any = None
    holes: list = field(default_factory=list)
    color: Any = None
    extra: dict = field(default_factory=dict)


@dataclass
class SegmentationResult:
    """Per-frame segmentation: ``labels (H, W)`` int64 (``-1`` = no segment), ``segments`` list of
    :class:`Segment`, optional ``normals (3, H, W)`` and ``meta`` (timings in ms, parameters)."""

    labels: Any
    segments: list
    normals: Any = None
    meta: dict = field(default_factory=dict)

    def by_id(self, sid: int) -> "Segment | None":
        for s in self.segments:
            if int(s.id) == int(sid):
                return s
        return None
