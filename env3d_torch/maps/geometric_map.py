"""Geometric map (GK): plane polygons and cylinders with IDs, fusion weights and versions.

Implements SPEC 4.7 (dissertation 6.7, equations 6.60–6.68):

* Planes are merge candidates when their normals agree, ``n1 . n2 > alpha_th`` (6.60, read
  as a cosine), the new centroid lies close to the map plane and vice versa,
  ``|n1 . c2 + d1| < d_th`` (the geometrically sound reading of 6.61, see SPEC), and the
  hulls overlap or touch within ``margin`` (tested exactly with the Vatti clipper, after a
  vectorised bounding-sphere pre-test). Fused plane = weighted mean of the parameters (6.62)
  with weight ``n_fusions x area``; both hulls are projected into the fused plane's 2-D frame,
  united with pyclipper (Vatti: convex, concave, holes) and lifted back to 3-D; the new ``d``
  follows from the fused normal and the centroid (6.63). Colour = weighted RGB mean.
* Cylinders are candidates when the axes agree (``|a1 . a2| > alpha_th``), the radii differ by
  less than ``r_th`` and either the origins are within ``r + o_th`` (6.64) or the origin offset
  runs along the axis (``|cos| > gamma_th``, 6.65); in addition the second origin must lie
  within ``p_th`` of the first axis (a documented addition: two parallel cans side by side are
  not one cylinder). Hulls are unrolled into ``(r * beta, h)`` (6.66–6.68, with the signed
  angle ``atan2`` instead of ``arccos`` so both sides of the reference direction are kept),
  united in 2-D, wrapped back across the ``+-pi`` seam, and rolled back onto the fused cylinder.

The candidate test of one segment against all entries is a handful of tensor operations over
per-entry arrays (normals/axes, offsets, centroids, bounding radii, radii); only the few
candidates go through the polygon clipper.

The map state is detached (float64, world frame). The fusion formulas are also available as
differentiable functions (:func:`fuse_planes`, :func:`fuse_cylinders`) for gradient checks and
learning code.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np
import pyclipper
import torch
from torch import Tensor

from .._checks import check_float, check_int, check_positive, check_shape, check_tensor
from ..types import Segment, SurfaceClass

__all__ = [
    "Polygon3D",
    "MapEntry",
    "GeometricMap",
    "fuse_planes",
    "fuse_cylinders",
    "plane_basis",
]

_S = 1e5  # clipper integer units per metre (10 micrometres)
_F64 = torch.float64


# ============================================================================ records
@dataclass
class Polygon3D:
    """One polygon with holes in 3-D: ``outer (N, 3)`` and ``holes`` list of ``(M, 3)``, metres."""

    outer: Tensor
    holes: list = field(default_factory=list)

    def num_points(self) -> int:
        return int(self.outer.shape[0]) + sum(int(h.shape[0]) for h in self.holes)


@dataclass
class MapEntry:
    """One entry of the geometric map (SPEC Table 5.2), world frame.

    Attributes:
        id: unique id (stable over fusions; the operator refers to entries by it).
        cls: :class:`SurfaceClass` (PLANE or CYLINDER; an operator may relabel, e.g. OTHER).
        params: float64 tensors. Planes: ``normal (3,)`` unit, ``d ()`` with ``n . x + d = 0``,
            ``centroid (3,)`` area centroid of the hull. Cylinders: ``axis (3,)`` unit,
            ``origin (3,)`` on the axis at the hull's centroid height, ``radius ()``,
            ``height (2,)`` min/max of ``(x - origin) . axis``, ``ref (3,)`` unit direction
            perpendicular to the axis where the unrolled angle is 0.
        hull: list of :class:`Polygon3D` (a union may consist of several pieces).
        color: ``(3,)`` RGB in ``[0,1]`` or ``None``.
        weight: fusion weight ``n_fusions x area``.
        n_fusions: number of segments merged into the entry.
        area: polygon area, m^2 (unrolled area for cylinders).
        first_seen, last_seen: timestamps, seconds.
        version: map version of the last change.
        hull_version: map version of the last change of the hull (transfer sends hulls only then).
        created_version: map version at which the entry was created.
    """

    id: int
    cls: SurfaceClass
    params: dict
    hull: list
    color: Tensor | None = None
    weight: float = 0.0
    n_fusions: int = 1
    area: float = 0.0
    first_seen: float = 0.0
    last_seen: float = 0.0
    version: int = 0
    hull_version: int = 0
    created_version: int = 0

    def num_hull_points(self) -> int:
        return sum(p.num_points() for p in self.hull)

    def copy(self) -> "MapEntry":
        return MapEntry(
            id=self.id, cls=self.cls, params={k: v.clone() for k, v in self.params.items()},
            hull=[Polygon3D(p.outer.clone(), [h.clone() for h in p.holes]) for p in self.hull],
            color=None if self.color is None else self.color.clone(), weight=self.weight,
            n_fusions=self.n_fusions, area=self.area, first_seen=self.first_seen, last_seen=self.last_seen,
            version=self.version, hull_version=self.hull_version, created_version=self.created_version,
        )


# ============================================================================ differentiable fusion
def fuse_planes(normals: Tensor, d: Tensor, weights: Tensor) -> tuple[Tensor, Tensor]:
    """Weighted plane fusion (6.62): ``(sum w_i (n_i, d_i)) / |sum w_i n_i|``.

    Args:
        normals: ``(K, 3)`` unit normals (same orientation).
        d: ``(K,)`` offsets (``n . x + d = 0``), metres.
        weights: ``(K,)`` non-negative weights (``n_fusions x area``).

    Returns:
        fused unit normal ``(3,)`` and offset ``()``. Differentiable.
    """
    check_float(normals, "normals")
    check_shape(normals, "normals", (None, 3))
    check_shape(d, "d", (normals.shape[0],))
    check_shape(weights, "weights", (normals.shape[0],))
    s = (weights[:, None] * normals).sum(0)
    nrm = s.norm().clamp_min(1e-12)
    return s / nrm, (weights * d).sum() / nrm


def fuse_cylinders(axes: Tensor, origins: Tensor, radii: Tensor, weights: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Weighted cylinder fusion: axis = normalised weighted sum of sign-aligned axes, origin and
    radius = weighted means. Returns ``axis (3,)``, ``origin (3,)``, ``radius ()``. Differentiable."""
    check_float(axes, "axes")
    check_shape(axes, "axes", (None, 3))
    K = axes.shape[0]
    check_shape(origins, "origins", (K, 3))
    check_shape(radii, "radii", (K,))
    check_shape(weights, "weights", (K,))
    sign = torch.where((axes * axes[:1].detach()).sum(-1) < 0, -1.0, 1.0).to(axes.dtype)
    a = (weights[:, None] * sign[:, None] * axes).sum(0)
    a = a / a.norm().clamp_min(1e-12)
    W = weights.sum().clamp_min(1e-12)
    o = (weights[:, None] * origins).sum(0) / W
    r = (weights * radii).sum() / W
    return a, o, r


# ============================================================================ 2-D polygon helpers
def plane_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic in-plane axes ``u, v`` (``u x v = n``) for a unit normal ``n``."""
    n0, n1, n2 = float(n[0]), float(n[1]), float(n[2])
    a = (abs(n0), abs(n1), abs(n2))
    k = a.index(min(a))
    # u = n x e_k, v = n x u (written out: np.cross is slow for single vectors)
    if k == 0:
        u = (0.0, n2, -n1)
    elif k == 1:
        u = (-n2, 0.0, n0)
    else:
        u = (n1, -n0, 0.0)
    s = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    u = (u[0] / s, u[1] / s, u[2] / s)
    v = (n1 * u[2] - n2 * u[1], n2 * u[0] - n0 * u[2], n0 * u[1] - n1 * u[0])
    return np.array(u), np.array(v)


def _path(xy: np.ndarray, positive: bool) -> list:
    p = np.round(np.asarray(xy, dtype=np.float64) * _S).astype(np.int64)
    if p.shape[0] >= 2 and (p[0] == p[-1]).all():
        p = p[:-1]
    q = p.tolist()
    if len(q) >= 3 and pyclipper.Orientation(q) != positive:
        q = q[::-1]
    return q


def _paths(polys2d: Sequence) -> list:
    """``[(outer (N,2), [holes])]`` metres -> clipper paths (outer positive, holes negative)."""
    out = []
    for outer, holes in polys2d:
        p = _path(outer, True)
        if len(p) >= 3:
            out.append(p)
            for h in holes:
                q = _path(h, False)
                if len(q) >= 3:
                    out.append(q)
    return out


def _area(paths: list) -> float:
    return float(sum(pyclipper.Area(p) for p in paths)) / (_S * _S)


def _offset(paths: list, delta: float, tree: bool = False):
    o = pyclipper.PyclipperOffset()
    o.AddPaths(paths, pyclipper.JT_MITER, pyclipper.ET_CLOSEDPOLYGON)
    return o.Execute2(delta * _S) if tree else o.Execute(delta * _S)


def _overlaps(a: list, b: list, margin: float) -> bool:
    """Do two path sets overlap or come closer than ``margin``?"""
    if not a or not b:
        return False
    if margin > 0:
        a = _offset(a, margin / 2)
        b = _offset(b, margin / 2)
    c = pyclipper.Pyclipper()
    try:
        c.AddPaths(a, pyclipper.PT_SUBJECT, True)
        c.AddPaths(b, pyclipper.PT_CLIP, True)
        res = c.Execute(pyclipper.CT_INTERSECTION, pyclipper.PFT_NONZERO, pyclipper.PFT_NONZERO)
    except pyclipper.ClipperException:
        return False
    return any(abs(pyclipper.Area(p)) > 0 for p in res)


def _tree_to_polys(tree) -> list:
    """PolyTree -> ``[(outer int path, [hole int paths])]`` (islands in holes become outers)."""
    out = []
    stack = list(tree.Childs)
    while stack:
        node = stack.pop()
        holes = []
        for h in node.Childs:
            holes.append(h.Contour)
            stack.extend(h.Childs)
        out.append((node.Contour, holes))
    return out


def _union(path_sets: Sequence[list], margin: float, simplify_eps: float, min_area: float) -> list:
    """United polygons (morphological closing by ``margin``, Douglas-Peucker ``simplify_eps``).

    Returns ``[(outer (N,2) float64 metres, [holes])]``, outers counter-clockwise.
    """
    import cv2

    allp = [p for s in path_sets for p in s]
    if not allp:
        return []
    if margin > 0:
        grown = _offset(allp, margin / 2)
        tree = _offset(grown, -margin / 2, tree=True)
    else:
        c = pyclipper.Pyclipper()
        c.AddPaths(allp, pyclipper.PT_SUBJECT, True)
        tree = c.Execute2(pyclipper.CT_UNION, pyclipper.PFT_NONZERO, pyclipper.PFT_NONZERO)

    def simp(path) -> np.ndarray | None:
        xy = np.asarray(path, dtype=np.float64) / _S
        if xy.shape[0] < 3:
            return None
        if simplify_eps > 0 and xy.shape[0] > 3:
            ref = xy.mean(0)
            s = cv2.approxPolyDP((xy - ref).astype(np.float32).reshape(-1, 1, 2), simplify_eps, True).reshape(-1, 2)
            xy = s.astype(np.float64) + ref
        if xy.shape[0] < 3:
            return None
        return xy

    res = []
    for outer, holes in _tree_to_polys(tree):
        o = simp(outer)
        if o is None or abs(_shoelace(o)) < min_area:
            continue
        hs = [h for h in (simp(h) for h in holes) if h is not None and abs(_shoelace(h)) >= min_area]
        res.append((o, hs))
    return res


def _nxt(a: np.ndarray) -> np.ndarray:
    """``a`` shifted by one row (like ``numpy.roll(a, -1, 0)``, without its overhead)."""
    return np.concatenate([a[1:], a[:1]])


def _shoelace(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.dot(x, _nxt(y)) - np.dot(y, _nxt(x)))


def _polys_area(polys: list) -> float:
    return sum(abs(_shoelace(o)) - sum(abs(_shoelace(h)) for h in hs) for o, hs in polys)


def _polys_centroid(polys: list) -> np.ndarray:
    """Area centroid of ``[(outer, holes)]`` 2-D polygons (holes subtract)."""
    A = 0.0
    C = np.zeros(2)
    for o, hs in polys:
        for ring, sgn in [(o, 1.0)] + [(h, -1.0) for h in hs]:
            x, y = ring[:, 0], ring[:, 1]
            x1, y1 = _nxt(x), _nxt(y)
            cr = x * y1 - x1 * y
            a = 0.5 * cr.sum()
            if abs(a) < 1e-18:
                continue
            cx = ((x + x1) * cr).sum() / (6 * a)
            cy = ((y + y1) * cr).sum() / (6 * a)
            w = sgn * abs(a)
            A += w
            C += w * np.array([cx, cy])
    if abs(A) < 1e-18:
        pts = np.concatenate([o for o, _ in polys]) if polys else np.zeros((1, 2))
        return pts.mean(0)
    return C / A


# ============================================================================ the map
class GeometricMap:
    """Geometric map of plane polygons and cylinders.

    Args:
        alpha_th: normal / axis agreement, cosine (SPEC 4.7: 0.97).
        d_th: distance of a new centroid from the map plane (and back), metres; the sound
            reading of 6.61 (SPEC 4.7 gives ``beta_th = 0.05``; this is its distance form).
        beta_th: optional extra angle test of 6.61 in its sound reading (offset between the
            centroids nearly in the plane: ``|n1 . dc| / |dc| < sin(beta_th)``), radians;
            ``None`` (default) disables it.
        margin: hulls that come closer than this still merge (touching views), metres; the
            union is a morphological closing by ``margin``.
        r_th: cylinder radius difference, metres (0.1).
        o_th: cylinder origins within ``r + o_th`` metres are candidates (6.64, ``o_th = r + 0.1``).
        gamma_th: origin offset along the axis, cosine (6.65, 0.97).
        p_th: largest distance of the new origin from the map cylinder's axis, metres.
        simplify_eps: Douglas-Peucker tolerance for united hulls, metres.
        hull_tol: a union that grows the entry's area by less than this fraction keeps the old
            hull (only parameters change; saves transfer bandwidth).
        arc_step: largest angle between rolled-back cylinder hull points, radians.
        min_area: polygons (and holes) smaller than this are dropped, m^2.
        min_segment_area: segments whose hull area is below this are not inserted, m^2
            (clutter; 0.002 m^2 keeps a 3 cm can seen over 10 cm of height).
        id_start: first id handed out (give operator-side maps a separate range).
        min_fusions: an entry is *confirmed* once this many segments were fused into it
            (1 = every entry is confirmed; not in source).
        prune_after: unconfirmed entries whose first sighting is more than this many seconds
            older than the current insert are removed (clutter and one-off segmentation
            artefacts; removals are transferred like any other); ``None`` = never prune.
    """

    def __init__(
        self,
        alpha_th: float = 0.97,
        d_th: float = 0.05,
        beta_th: float | None = None,
        margin: float = 0.02,
        r_th: float = 0.1,
        o_th: float = 0.1,
        gamma_th: float = 0.97,
        p_th: float = 0.05,
        simplify_eps: float = 0.005,
        hull_tol: float = 0.01,
        arc_step: float = 0.15,
        min_area: float = 1e-4,
        min_segment_area: float = 0.002,
        id_start: int = 1,
        min_fusions: int = 1,
        prune_after: float | None = None,
    ) -> None:
        self.alpha_th = _check_cos(alpha_th, "alpha_th")
        self.d_th = check_positive(d_th, "d_th")
        self.beta_th = None if beta_th is None else check_positive(beta_th, "beta_th")
        self.margin = check_positive(margin, "margin", allow_zero=True)
        self.r_th = check_positive(r_th, "r_th")
        self.o_th = check_positive(o_th, "o_th", allow_zero=True)
        self.gamma_th = _check_cos(gamma_th, "gamma_th")
        self.p_th = check_positive(p_th, "p_th")
        self.simplify_eps = check_positive(simplify_eps, "simplify_eps", allow_zero=True)
        self.hull_tol = check_positive(hull_tol, "hull_tol", allow_zero=True)
        self.arc_step = check_positive(arc_step, "arc_step")
        self.min_area = check_positive(min_area, "min_area", allow_zero=True)
        self.min_segment_area = check_positive(min_segment_area, "min_segment_area", allow_zero=True)
        self._next_id = check_int(id_start, "id_start", minimum=0)
        self.min_fusions = check_int(min_fusions, "min_fusions", minimum=1)
        self.prune_after = None if prune_after is None else check_positive(prune_after, "prune_after", allow_zero=True)
        self.pruned = 0  # entries removed by prune() (never confirmed)
        self._entries: dict[int, MapEntry] = {}
        self._removed: dict[int, tuple[int, int]] = {}  # id -> (created_version, removed_version)
        self.version = 0
        self.remote_version = 0  # last version of the peer applied here (see transfer.apply_changes)
        self.timings: dict[str, float] = {"candidates": 0.0, "clip": 0.0, "n": 0}
        self.skipped = 0  # segments with non-physical parameters (non-finite, radius <= 0, zero normal)
        # per-entry arrays for the vectorised candidate test
        self._cap = 0
        self._row: dict[int, int] = {}
        self._free: list[int] = []
        self._grow(64)

    # ------------------------------------------------------------------ container
    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, id: int) -> bool:
        return int(id) in self._entries

    def __iter__(self):
        return iter(self.entries)

    def __repr__(self) -> str:
        n = sum(1 for e in self._entries.values() if e.cls == SurfaceClass.PLANE)
        return f"GeometricMap({len(self)} entries: {n} planes, {len(self) - n} other; version={self.version})"

    @property
    def entries(self) -> list[MapEntry]:
        """Entries sorted by id."""
        return [self._entries[k] for k in sorted(self._entries)]

    def get(self, id: int) -> MapEntry:
        """The entry ``id``. Raises ``KeyError`` naming the id."""
        try:
            return self._entries[int(id)]
        except KeyError:
            raise KeyError(f"id {id} is not in the map") from None

    def num_hull_points(self) -> int:
        return sum(e.num_hull_points() for e in self._entries.values())

    # ------------------------------------------------------------------ arrays
    def _grow(self, cap: int) -> None:
        old = self._cap
        def ext(t: Tensor | None, shape, fill=0.0, dtype=_F64):
            n = torch.full((cap,) + shape, fill, dtype=dtype)
            if t is not None:
                n[:old] = t
            return n
        g = getattr
        self._a_active = ext(g(self, "_a_active", None), (), False, torch.bool)
        self._a_cls = ext(g(self, "_a_cls", None), (), -1, torch.int64)
        self._a_n = ext(g(self, "_a_n", None), (3,))
        self._a_d = ext(g(self, "_a_d", None), ())
        self._a_c = ext(g(self, "_a_c", None), (3,))
        self._a_R = ext(g(self, "_a_R", None), ())
        self._a_r = ext(g(self, "_a_r", None), ())
        self._a_w = ext(g(self, "_a_w", None), ())
        self._a_id = ext(g(self, "_a_id", None), (), -1, torch.int64)
        self._free.extend(range(cap - 1, old - 1, -1))
        self._cap = cap

    def _sync(self, e: MapEntry) -> None:
        row = self._row.get(e.id)
        if row is None:
            if not self._free:
                self._grow(self._cap * 2)
            row = self._free.pop()
            self._row[e.id] = row
        p = e.params
        self._a_active[row] = True
        self._a_cls[row] = int(e.cls)
        self._a_id[row] = e.id
        self._a_w[row] = e.weight
        pts = _hull_points(e.hull)
        if e.cls == SurfaceClass.CYLINDER or ("axis" in p and "normal" not in p):
            self._a_n[row] = p["axis"]
            self._a_c[row] = p["origin"]
            self._a_r[row] = p["radius"]
            self._a_d[row] = 0.0
        else:
            self._a_n[row] = p["normal"]
            self._a_d[row] = p["d"]
            self._a_c[row] = p["centroid"]
            self._a_r[row] = 0.0
        c = self._a_c[row]
        self._a_R[row] = float((pts - c).norm(dim=1).max()) if pts.shape[0] else 0.0

    def _unsync(self, id: int) -> None:
        row = self._row.pop(id, None)
        if row is not None:
            self._a_active[row] = False
            self._a_cls[row] = -1
            self._free.append(row)

    # ------------------------------------------------------------------ insertion
    def insert(self, segments: Iterable[Segment], T_wc: Tensor, timestamp: float = 0.0) -> list[int | None]:
        """Merge the segments of one frame into the map.

        Args:
            segments: :class:`~env3d_torch.Segment` records in the camera frame (PLANE and
                CYLINDER are used; other classes and segments without a hull are skipped), or a
                :class:`~env3d_torch.SegmentationResult`.
            T_wc: ``(4, 4)`` camera-to-world pose (float64 preferred).
            timestamp: seconds.

        Returns:
            For each segment the id of the entry it went into (new or merged), or ``None``
            (skipped: other class, no hull, degenerate hull, or non-physical parameters such as
            a non-finite value or a radius <= 0 — counted in :attr:`skipped`).

        Raises:
            TypeError / ValueError: malformed input (not a Segment, missing parameters, wrong
                shapes, bad ``T_wc``).
        """
        import time

        from ..types import SegmentationResult

        if isinstance(segments, SegmentationResult):
            segments = segments.segments
        if segments is None or isinstance(segments, (Segment, str, bytes)):
            raise TypeError(f"segments must be a list of Segment records (or a SegmentationResult), got {type(segments).__name__}")
        segments = list(segments)
        check_tensor(T_wc, "T_wc")
        check_float(T_wc, "T_wc")
        if T_wc.dim() == 3 and T_wc.shape[0] == 1:
            T_wc = T_wc[0]
        check_shape(T_wc, "T_wc", (4, 4))
        if not torch.isfinite(T_wc).all():
            raise ValueError("T_wc must be finite")
        timestamp = float(timestamp)
        T = T_wc.detach().to(_F64).cpu()
        self.version += 1
        out: list[int | None] = []
        for i, s in enumerate(segments):
            if not isinstance(s, Segment):
                raise TypeError(f"segments[{i}] must be a Segment, got {type(s).__name__}")
            cls = SurfaceClass.parse(s.cls)
            if cls not in (SurfaceClass.PLANE, SurfaceClass.CYLINDER) or s.hull is None:
                out.append(None)
                continue
            t0 = time.perf_counter()
            new = self._entry_from_segment(s, cls, T, timestamp, f"segments[{i}]")
            if new is None:
                out.append(None)
                continue
            out.append(self._insert_entry(new))
            self.timings["n"] += 1
            self.timings["total"] = self.timings.get("total", 0.0) + time.perf_counter() - t0
        if self.prune_after is not None:
            self.prune(timestamp)
        return out

    def prune(self, now: float, min_fusions: int | None = None, prune_after: float | None = None) -> list[int]:
        """Remove entries with fewer than ``min_fusions`` fused segments first seen more than
        ``prune_after`` seconds before ``now`` (defaults: the map's settings). Returns their ids."""
        mf = self.min_fusions if min_fusions is None else check_int(min_fusions, "min_fusions", minimum=1)
        pa = self.prune_after if prune_after is None else check_positive(prune_after, "prune_after", allow_zero=True)
        if pa is None or mf <= 1:
            return []
        now = float(now)
        ids = [e.id for e in self._entries.values() if e.n_fusions < mf and now - e.first_seen > pa]
        if ids:
            self.version += 1
        for i in ids:
            self._drop(i)
        self.pruned += len(ids)
        return ids

    def _entry_from_segment(self, s: Segment, cls: SurfaceClass, T: Tensor, ts: float, name: str) -> MapEntry | None:
        # small per-segment geometry: NumPy (torch's per-op overhead dominates at this size)
        Tn = T.numpy()
        R, t = Tn[:3, :3], Tn[:3, 3]
        hull = _as_np(s.hull, f"{name}.hull")
        holes = [_as_np(h, f"{name}.holes[{j}]") for j, h in enumerate(s.holes or [])]
        if hull.shape[0] < 3:
            return None
        hull_w = torch.from_numpy(hull @ R.T + t)
        holes_w = [torch.from_numpy(h @ R.T + t) for h in holes if h.shape[0] >= 3]
        col = None
        if s.color is not None:
            c = np.asarray(s.color.detach().cpu() if isinstance(s.color, Tensor) else s.color, dtype=np.float64).reshape(-1)
            if c.size != 3:
                raise ValueError(f"{name}.color must have 3 values, got {c.size}")
            col = torch.from_numpy(c.copy()) if np.isfinite(c).all() else None
        p = s.params or {}
        if cls == SurfaceClass.PLANE:
            n = _param_np(p, "normal", (3,), name)
            d = float(_param_np(p, "d", (), name))
            nn = float(np.sqrt(n @ n))
            if not (np.isfinite(n).all() and math.isfinite(d) and nn > 1e-9):
                self.skipped += 1
                return None
            n, d = n / nn, d / nn
            nw = R @ n
            nw_t = torch.from_numpy(nw)
            dw = torch.tensor(d - float(nw @ t), dtype=_F64)
            e = MapEntry(id=-1, cls=cls, params={"normal": nw_t, "d": dw}, hull=[Polygon3D(hull_w, holes_w)], color=col,
                         n_fusions=1, first_seen=ts, last_seen=ts)
            sets, o, u, v = self._plane_polys([e.hull], nw_t, dw)
            polys2d = _union(sets, 0.0, self.simplify_eps, self.min_area)
            if not polys2d:
                return None
            self._set_plane_geometry(e, nw_t, dw, sets, o, u, v, polys2d)
        else:
            a = _param_np(p, "axis", (3,), name)
            o = _param_np(p, "origin", (3,), name)
            r = float(_param_np(p, "radius", (), name))
            an = float(np.sqrt(a @ a))
            # non-physical fits from upstream (non-finite, zero axis, radius <= 0): skip, count
            if not (np.isfinite(a).all() and np.isfinite(o).all() and math.isfinite(r) and an > 1e-9 and r > 0):
                self.skipped += 1
                return None
            a = torch.from_numpy(R @ (a / an))
            o = torch.from_numpy(R @ o + t)
            rt = torch.tensor(r, dtype=_F64)
            ref = _perp_ref(a, o, hull_w)
            e = MapEntry(id=-1, cls=cls, params={"axis": a, "origin": o, "radius": rt, "ref": ref},
                         hull=[Polygon3D(hull_w, holes_w)], color=col, n_fusions=1, first_seen=ts, last_seen=ts)
            sets = self._unroll([e.hull], a, o, rt, ref)
            polys2d = _union(sets, 0.0, self.simplify_eps, self.min_area)
            polys2d = _wrap(polys2d, r, self.margin, self.simplify_eps, self.min_area)
            if not polys2d:
                return None
            self._set_cyl_geometry(e, a, o, r, ref, polys2d)
        if e.area < self.min_segment_area:
            return None
        e.weight = e.n_fusions * e.area
        return e

    def _plane_polys(self, hulls: list[list[Polygon3D]], n: Tensor, d: Tensor):
        nn = n.numpy()
        o = -float(d) * nn
        u, v = plane_basis(nn)
        B = np.stack([u, v], 1)
        sets = []
        for hull in hulls:
            polys = [(((p.outer.numpy() - o) @ B), [((h.numpy() - o) @ B) for h in p.holes]) for p in hull]
            sets.append(_paths(polys))
        return sets, o, u, v

    def _set_plane_geometry(self, e: MapEntry, n: Tensor, d: Tensor, path_sets, o, u, v, polys2d=None) -> None:
        if polys2d is None:
            polys2d = _union(path_sets, 0.0, 0.0, 0.0)
        B = np.stack([u, v], 0)
        e.hull = [Polygon3D(torch.from_numpy(o + po @ B), [torch.from_numpy(o + h @ B) for h in hs]) for po, hs in polys2d]
        e.area = _polys_area(polys2d)
        c2 = _polys_centroid(polys2d)
        c = torch.from_numpy(o + c2 @ B)
        e.params = {"normal": n.clone(), "d": -(n @ c), "centroid": c}

    def _unroll(self, hulls: list[list[Polygon3D]], a: Tensor, o: Tensor, r: Tensor | float, ref: Tensor) -> list:
        """Unroll 3-D cylinder hulls into ``(r * beta, h)`` path sets (one per hull)."""
        an, on, xn = a.numpy(), o.numpy(), ref.numpy()
        yn = np.cross(an, xn)
        r = float(r)
        sets = []

        def ring(P: np.ndarray) -> np.ndarray:
            rel = P - on
            h = rel @ an
            beta = np.unwrap(np.arctan2(rel @ yn, rel @ xn))
            m = beta.mean()
            beta = beta - 2 * np.pi * np.round(m / (2 * np.pi))
            return np.stack([r * beta, h], 1)

        for hull in hulls:
            polys = [(ring(p.outer.numpy()), [ring(h.numpy()) for h in p.holes]) for p in hull]
            sets.append(_paths(polys))
        return sets

    def _set_cyl_geometry(self, e: MapEntry, a: Tensor, o: Tensor, r: float, ref: Tensor, polys2d: list) -> None:
        # re-centre the origin at the centroid height (dissertation D.2)
        hc = float(_polys_centroid(polys2d)[1]) if polys2d else 0.0
        polys2d = [(po - [0.0, hc], [h - [0.0, hc] for h in hs]) for po, hs in polys2d]
        o = o + hc * a
        e.area = _polys_area(polys2d)
        hs_all = np.concatenate([po[:, 1] for po, _ in polys2d])
        e.params = {"axis": a.clone(), "origin": o.clone(), "radius": torch.tensor(r, dtype=_F64),
                    "height": torch.tensor([hs_all.min(), hs_all.max()], dtype=_F64), "ref": ref.clone()}
        e.hull = [Polygon3D(self._roll(po, a, o, r, ref), [self._roll(h, a, o, r, ref) for h in hs]) for po, hs in polys2d]

    def _roll(self, bh: np.ndarray, a: Tensor, o: Tensor, r: float, ref: Tensor) -> Tensor:
        """Roll a ``(b, h)`` ring back onto the cylinder, densified to ``arc_step``."""
        step = self.arc_step * r
        nxt = _nxt(bh)
        db = np.abs(nxt[:, 0] - bh[:, 0])
        k = np.maximum(1, np.ceil(db / step).astype(np.int64))
        idx = np.repeat(np.arange(bh.shape[0]), k)
        frac = np.concatenate([np.arange(n) / n for n in k])
        pts = bh[idx] + (nxt[idx] - bh[idx]) * frac[:, None]
        beta = pts[:, 0] / r
        an, xn = a.numpy(), ref.numpy()
        yn = np.cross(an, xn)
        P = o.numpy() + r * (np.cos(beta)[:, None] * xn + np.sin(beta)[:, None] * yn) + pts[:, 1:2] * an
        return torch.from_numpy(P)

    def _candidates(self, e: MapEntry) -> Tensor:
        """Rows of all entries that are merge candidates for ``e`` (vectorised over entries)."""
        act = self._a_active & (self._a_cls == int(e.cls))
        p = e.params
        c2 = p["centroid"] if e.cls == SurfaceClass.PLANE else p["origin"]
        R2 = float((_hull_points(e.hull) - c2).norm(dim=1).max())
        dc = c2[None] - self._a_c
        dist = dc.norm(dim=1)
        near = dist <= self._a_R + R2 + self.margin
        if e.cls == SurfaceClass.PLANE:
            n2, d2 = p["normal"], p["d"]
            cos = self._a_n @ n2
            ok = act & near & (cos > self.alpha_th)
            ok &= ((self._a_n @ c2) + self._a_d).abs() < self.d_th
            ok &= ((self._a_c @ n2) + d2).abs() < self.d_th
            if self.beta_th is not None:
                off = (dc @ n2).abs() / dist.clamp_min(1e-12)
                ok &= (off < math.sin(self.beta_th)) | (dist < 1e-9)
        else:
            a2, r2 = p["axis"], p["radius"]
            cos = (self._a_n @ a2).abs()
            ok = act & near & (cos > self.alpha_th) & ((self._a_r - r2).abs() < self.r_th)
            along = (dc * self._a_n).sum(1)
            close = dist < self._a_r + self.o_th
            axial = along.abs() / dist.clamp_min(1e-12) > self.gamma_th
            perp = (dist.square() - along.square()).clamp_min(0).sqrt()
            ok &= (close | axial) & (perp < self.p_th)
        return torch.nonzero(ok).flatten()

    def _insert_entry(self, new: MapEntry) -> int:
        import time

        t0 = time.perf_counter()
        rows = self._candidates(new).tolist()
        t1 = time.perf_counter()
        self.timings["candidates"] += t1 - t0
        cands = [self._entries[int(self._a_id[r])] for r in rows]
        if cands:
            merged = self._merge(new, cands)
            self.timings["clip"] += time.perf_counter() - t1
            if merged is not None:
                return merged
        new.id = self._take_id()
        new.version = new.hull_version = new.created_version = self.version
        self._entries[new.id] = new
        self._sync(new)
        return new.id

    def _take_id(self) -> int:
        # ids are never reused, and ids received from a peer (another range) are skipped
        while self._next_id in self._entries or self._next_id in self._removed:
            self._next_id += 1
        i = self._next_id
        self._next_id += 1
        return i

    def _merge(self, new: MapEntry, cands: list[MapEntry]) -> int | None:
        if new.cls == SurfaceClass.PLANE:
            return self._merge_planes(new, cands)
        return self._merge_cylinders(new, cands)

    def _merge_planes(self, new: MapEntry, cands: list[MapEntry]) -> int | None:
        # exact overlap test, each candidate in its own plane frame
        hit = []
        for c in cands:
            sets, _, _, _ = self._plane_polys([c.hull, new.hull], c.params["normal"], c.params["d"])
            if _overlaps(sets[0], sets[1], self.margin):
                hit.append((c, sets[0], sets[1]))
        if not hit:
            return None
        group = [h[0] for h in hit]
        main = max(group, key=lambda c: (c.weight, -c.id))
        allE = group + [new]
        w = torch.tensor([x.weight for x in allE], dtype=_F64)
        n, d = fuse_planes(torch.stack([x.params["normal"] for x in allE]), torch.stack([x.params["d"] for x in allE]), w)
        old_area = sum(c.area for c in group)
        if len(group) == 1:
            # growth of the union, measured in the candidate's frame (the area hardly depends on
            # the small tilt between the candidate and the fused plane)
            growth = _area(pyclipper_union([hit[0][1], hit[0][2]])) - main.area
        else:
            growth = float("inf")
        keep_hull = len(group) == 1 and growth <= self.hull_tol * max(main.area, 1e-12)
        if not keep_hull:
            sets, o, u, v = self._plane_polys([x.hull for x in allE], n, d)
        if keep_hull:
            # parameters move, the hull stays: project the stored hull onto the fused plane
            polys2d = None
            cen = main.params["centroid"]
            cen = cen - (n @ cen + d) * n
            main.params = {"normal": n, "d": -(n @ cen), "centroid": cen}
        else:
            polys2d = _union(sets, self.margin, self.simplify_eps, self.min_area)
            if not polys2d:
                return None
            self._set_plane_geometry(main, n, d, sets, o, u, v, polys2d)
            main.hull_version = self.version
        self._finish_merge(main, group, new, w, old_area)
        return main.id

    def _merge_cylinders(self, new: MapEntry, cands: list[MapEntry]) -> int | None:
        hit = []
        for c in cands:
            sets = self._unroll([c.hull, new.hull], c.params["axis"], c.params["origin"], c.params["radius"], c.params["ref"])
            if _overlaps(sets[0], sets[1], self.margin) or _overlaps(sets[0], _shift(sets[1], 2 * math.pi * float(c.params["radius"])), self.margin) \
                    or _overlaps(sets[0], _shift(sets[1], -2 * math.pi * float(c.params["radius"])), self.margin):
                hit.append(c)
        if not hit:
            return None
        group = hit
        main = max(group, key=lambda c: (c.weight, -c.id))
        allE = group + [new]
        w = torch.tensor([x.weight for x in allE], dtype=_F64)
        axes = torch.stack([x.params["axis"] for x in allE])
        axes = torch.where((axes @ main.params["axis"])[:, None] < 0, -axes, axes)
        a, o, r = fuse_cylinders(axes, torch.stack([x.params["origin"] for x in allE]),
                                 torch.stack([x.params["radius"] for x in allE]), w)
        ref = main.params["ref"] - (main.params["ref"] @ a) * a
        ref = ref / ref.norm().clamp_min(1e-12)
        sets = self._unroll([x.hull for x in allE], a, o, r, ref)
        old_area = sum(c.area for c in group)
        polys2d = _union(sets, self.margin, self.simplify_eps, self.min_area)
        polys2d = _wrap(polys2d, float(r), self.margin, self.simplify_eps, self.min_area)
        if not polys2d:
            return None
        new_area = _polys_area(polys2d)
        keep_hull = len(group) == 1 and new_area - main.area <= self.hull_tol * max(main.area, 1e-12)
        if keep_hull:
            oc = o + ((main.params["origin"] - o) @ a) * a
            h = main.params["height"].clone()
            main.params = {"axis": a, "origin": oc, "radius": r, "height": h, "ref": ref}
        else:
            self._set_cyl_geometry(main, a, o, float(r), ref, polys2d)
            main.hull_version = self.version
        self._finish_merge(main, group, new, w, old_area)
        return main.id

    def _finish_merge(self, main: MapEntry, group: list[MapEntry], new: MapEntry, w: Tensor, old_area: float) -> None:
        allE = group + [new]
        cols = [(x.color, float(wi)) for x, wi in zip(allE, w) if x.color is not None]
        if cols:
            W = sum(c[1] for c in cols)
            main.color = sum(c[0] * c[1] for c in cols) / max(W, 1e-12) if W > 0 else cols[0][0]
        main.n_fusions = sum(x.n_fusions for x in allE)
        main.weight = main.n_fusions * main.area
        main.first_seen = min(x.first_seen for x in allE)
        main.last_seen = max(x.last_seen for x in allE)
        main.version = self.version
        for g in group:
            if g is not main:
                self._drop(g.id)
        self._sync(main)

    def _drop(self, id: int) -> None:
        e = self._entries.pop(id)
        self._removed[id] = (e.created_version, self.version)
        self._unsync(id)

    # ------------------------------------------------------------------ operator edits (A8)
    def delete(self, id: int) -> None:
        """Remove entry ``id`` (KeyError if absent)."""
        self.get(id)
        self.version += 1
        self._drop(int(id))

    def move(self, id: int, T: Tensor) -> MapEntry:
        """Apply the rigid transform ``T (4, 4)`` (world -> world) to entry ``id``."""
        e = self.get(id)
        check_float(T, "T")
        check_shape(T, "T", (4, 4))
        T = T.detach().to(_F64).cpu()
        R, t = T[:3, :3], T[:3, 3]
        if not torch.allclose(R @ R.T, torch.eye(3, dtype=_F64), atol=1e-6) or not torch.isfinite(T).all():
            raise ValueError("T must be a finite rigid transform (orthonormal rotation)")
        self.version += 1
        p = dict(e.params)
        if "normal" in p:
            n = R @ p["normal"]
            c = R @ p["centroid"] + t
            p.update(normal=n, centroid=c, d=-(n @ c))
        if "axis" in p:
            p.update(axis=R @ p["axis"], origin=R @ p["origin"] + t, ref=R @ p["ref"])
        e.params = p
        e.hull = [Polygon3D(q.outer @ R.T + t, [h @ R.T + t for h in q.holes]) for q in e.hull]
        e.version = e.hull_version = self.version
        self._sync(e)
        return e

    def relabel(self, id: int, cls: SurfaceClass | int | str) -> MapEntry:
        """Change the class of entry ``id`` (e.g. to OTHER). PLANE needs plane parameters,
        CYLINDER cylinder parameters (ValueError otherwise)."""
        e = self.get(id)
        c = SurfaceClass.parse(cls)
        if c == SurfaceClass.PLANE and "normal" not in e.params:
            raise ValueError(f"cls: entry {id} has no plane parameters; delete it and add a plane instead")
        if c == SurfaceClass.CYLINDER and "axis" not in e.params:
            raise ValueError(f"cls: entry {id} has no cylinder parameters; delete it and add a cylinder instead")
        self.version += 1
        e.cls = c
        e.version = self.version
        self._sync(e)
        return e

    def add(self, entry: MapEntry) -> int:
        """Add an entry (operator edit). ``entry.id < 0`` gets a new id; an id already in the map
        raises ValueError. Returns the id."""
        if not isinstance(entry, MapEntry):
            raise TypeError(f"entry must be a MapEntry, got {type(entry).__name__}")
        _validate_entry(entry, "entry")
        e = entry.copy()
        if e.id is None or e.id < 0:
            e.id = self._take_id()
        elif e.id in self._entries:
            raise ValueError(f"entry: id {e.id} is already in the map")
        self.version += 1
        e.version = e.hull_version = e.created_version = self.version
        self._removed.pop(e.id, None)
        self._entries[e.id] = e
        self._sync(e)
        return e.id

    def _put(self, e: MapEntry, hull_changed: bool) -> None:
        """Set (create or replace) an entry as it is, at the current version (transfer)."""
        if e.id in self._entries:
            old = self._entries[e.id]
            e.created_version = old.created_version
            if not hull_changed:
                e.hull = old.hull
                e.hull_version = old.hull_version
            else:
                e.hull_version = self.version
        else:
            e.created_version = e.hull_version = self.version
        e.version = self.version
        self._removed.pop(e.id, None)
        self._entries[e.id] = e
        self._sync(e)

    # ------------------------------------------------------------------ versions (A7)
    def changes_since(self, version: int) -> tuple[list[MapEntry], list[MapEntry], list[int]]:
        """Entries added and changed since ``version`` (each sorted by id) and removed ids."""
        version = check_int(version, "version", minimum=0)
        added, changed = [], []
        for e in self.entries:
            if e.created_version > version:
                added.append(e)
            elif e.version > version:
                changed.append(e)
        removed = sorted(i for i, (cv, rv) in self._removed.items() if rv > version and cv <= version)
        return added, changed, removed

    # ------------------------------------------------------------------ queries
    def near(self, point: Tensor | Sequence[float], radius: float) -> list[int]:
        """Ids of entries whose surface comes within ``radius`` metres of ``point (3,)``,
        nearest first."""
        p = torch.as_tensor(point, dtype=_F64).reshape(-1)
        if p.numel() != 3 or not torch.isfinite(p).all():
            raise ValueError(f"point must be 3 finite values, got {tuple(p.shape)}")
        radius = check_positive(radius, "radius", allow_zero=True)
        act = self._a_active
        pre = act & ((p[None] - self._a_c).norm(dim=1) <= self._a_R + radius)
        res = []
        for row in torch.nonzero(pre).flatten().tolist():
            e = self._entries[int(self._a_id[row])]
            dist = self.distance(e.id, p)
            if dist <= radius:
                res.append((dist, e.id))
        return [i for _, i in sorted(res)]

    def distance(self, id: int, point: Tensor) -> float:
        """Distance (metres) from ``point (3,)`` to the surface of entry ``id`` (planes: exact;
        cylinders: radial offset combined with the distance in the unrolled hull)."""
        import cv2

        e = self.get(id)
        p = torch.as_tensor(point, dtype=_F64).reshape(3)
        if "normal" in e.params:
            n, d = e.params["normal"], e.params["d"]
            off = float(n @ p + d)
            o = -float(d) * n.numpy()
            u, v = plane_basis(n.numpy())
            B = np.stack([u, v], 1)
            q = (p.numpy() - o) @ B
            polys = [((x.outer.numpy() - o) @ B, [(h.numpy() - o) @ B for h in x.holes]) for x in e.hull]
        else:
            a, oo, r, ref = e.params["axis"], e.params["origin"], float(e.params["radius"]), e.params["ref"]
            rel = p - oo
            h = float(rel @ a)
            perp = rel - h * a
            off = float(perp.norm()) - r
            sets = self._unroll([e.hull], a, oo, r, ref)
            y = torch.linalg.cross(a, ref)
            q = np.array([r * math.atan2(float(perp @ y), float(perp @ ref)), h])
            polys = [(np.asarray(pp, dtype=np.float64) / _S, []) for pp in sets[0]]
        inside = False
        best = float("inf")
        for outer, holes in polys:
            s = cv2.pointPolygonTest(outer.astype(np.float32).reshape(-1, 1, 2), (float(q[0]), float(q[1])), True)
            in_hole = False
            for hh in holes:
                sh = cv2.pointPolygonTest(hh.astype(np.float32).reshape(-1, 1, 2), (float(q[0]), float(q[1])), True)
                best = min(best, abs(sh))
                in_hole |= sh > 0
            if s >= 0 and not in_hole:
                inside = True
            best = min(best, abs(s))
        inplane = 0.0 if inside else best
        return math.hypot(off, inplane)

    def horizontal_planes(
        self,
        height_range: tuple[float, float] = (0.6, 0.9),
        up: Sequence[float] | Tensor = (0.0, -1.0, 0.0),
        floor: float = 0.0,
        cos_th: float = 0.97,
        min_area: float = 0.05,
    ) -> list[MapEntry]:
        """Table candidates (SPEC 4.9): horizontal plane entries at table height.

        Args:
            height_range: ``(lo, hi)`` height of the plane above ``floor`` along ``up``, metres.
            up: world up direction (default ``(0, -1, 0)``: camera-like world, y down).
            floor: height of the floor along ``up`` (``up . x`` on the floor), metres.
            cos_th: ``|n . up|`` must exceed this cosine.
            min_area: smallest polygon area, m^2.

        Returns:
            Matching plane entries, largest first.
        """
        upv = torch.as_tensor(up, dtype=_F64).reshape(-1)
        if upv.numel() != 3 or not (upv.norm() > 0):
            raise ValueError("up must be a non-zero 3-vector")
        upv = upv / upv.norm()
        lo, hi = (float(x) for x in height_range)
        if not lo <= hi:
            raise ValueError(f"height_range must be (lo, hi) with lo <= hi, got {height_range}")
        act = self._a_active & (self._a_cls == int(SurfaceClass.PLANE))
        hgt = self._a_c @ upv - float(floor)
        ok = act & ((self._a_n @ upv).abs() > cos_th) & (hgt >= lo) & (hgt <= hi)
        res = [self._entries[int(self._a_id[r])] for r in torch.nonzero(ok).flatten().tolist()]
        res = [e for e in res if e.area >= min_area]
        return sorted(res, key=lambda e: -e.area)

    # ------------------------------------------------------------------ export (see export.py)
    def to_dict(self) -> dict:
        from .export import map_to_dict

        return map_to_dict(self)

    def to_json(self, path=None, indent: int | None = None, decimals: int = 4) -> str:
        """JSON text of the map (and written to ``path`` if given). See :mod:`.export`."""
        from .export import map_to_json

        return map_to_json(self, path=path, indent=indent, decimals=decimals)

    @classmethod
    def from_json(cls, text: str, **kwargs) -> "GeometricMap":
        from .export import map_from_json

        return map_from_json(text, **kwargs)

    def to_mesh(self):
        from .export import map_to_mesh

        return map_to_mesh(self)

    def export_mesh(self, path):
        from .export import write_mesh

        return write_mesh(self, path)

    def render_png(self, path, **kwargs):
        from .export import render_png

        return render_png(self, path, **kwargs)


# ============================================================================ small helpers
def pyclipper_union(sets: Sequence[list]) -> list:
    allp = [p for s in sets for p in s]
    if not allp:
        return []
    c = pyclipper.Pyclipper()
    c.AddPaths(allp, pyclipper.PT_SUBJECT, True)
    return c.Execute(pyclipper.CT_UNION, pyclipper.PFT_NONZERO, pyclipper.PFT_NONZERO)


def _shift(paths: list, db: float) -> list:
    k = int(round(db * _S))
    return [[[x + k, y] for x, y in p] for p in paths]


def _wrap(polys2d: list, r: float, margin: float, eps: float, min_area: float) -> list:
    """Fold unrolled polygons that run past ``+-pi r`` back into the band ``[-pi r, pi r]``."""
    if not polys2d:
        return polys2d
    L = math.pi * r
    paths = _paths(polys2d)
    allx = np.concatenate([np.asarray(p)[:, 0] for p in paths]) / _S
    if allx.min() >= -L and allx.max() <= L:
        return polys2d
    ally = np.concatenate([np.asarray(p)[:, 1] for p in paths]) / _S
    y0, y1 = ally.min() - 1.0, ally.max() + 1.0
    pieces = []
    for k in (-1, 0, 1):
        lo, hi = (2 * k - 1) * L, (2 * k + 1) * L
        box = _path(np.array([[lo, y0], [hi, y0], [hi, y1], [lo, y1]]), True)
        c = pyclipper.Pyclipper()
        c.AddPaths(paths, pyclipper.PT_SUBJECT, True)
        c.AddPath(box, pyclipper.PT_CLIP, True)
        part = c.Execute(pyclipper.CT_INTERSECTION, pyclipper.PFT_NONZERO, pyclipper.PFT_NONZERO)
        if part:
            pieces.append(_shift(part, -2 * k * L))
    return _union(pieces, 0.0, eps, min_area)


def _hull_points(hull: list) -> Tensor:
    pts = [p.outer for p in hull]
    return torch.cat(pts) if pts else torch.zeros(0, 3, dtype=_F64)


def _perp_ref(a: Tensor, o: Tensor, pts: Tensor) -> Tensor:
    """Unit direction perpendicular to ``a`` from the axis towards the mean of ``pts``."""
    rel = pts.mean(0) - o
    x = rel - (rel @ a) * a
    if x.norm() < 1e-9:
        e = torch.zeros(3, dtype=_F64)
        e[int(torch.argmin(a.abs()))] = 1.0
        x = e - (e @ a) * a
    return x / x.norm()


def _as_np(x: Any, name: str) -> np.ndarray:
    """Points ``(N, 3)`` (tensor or array, any float dtype/device) -> finite float64 NumPy rows."""
    if isinstance(x, Tensor):
        if not x.is_floating_point():
            raise TypeError(f"{name} must be a float array of points (N, 3), got dtype {x.dtype}")
        a = x.detach().cpu().numpy()
    else:
        a = np.asarray(x)
        if not np.issubdtype(a.dtype, np.floating):
            raise TypeError(f"{name} must be a float array of points (N, 3), got dtype {a.dtype}")
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {tuple(a.shape)}")
    a = a.astype(np.float64, copy=False)
    ok = np.isfinite(a).all(1)
    return a if ok.all() else a[ok]


def _param_np(p: dict, key: str, shape: tuple, name: str) -> np.ndarray:
    if key not in p:
        raise ValueError(f"{name}.params is missing {key!r}")
    v = p[key]
    a = (v.detach().cpu().numpy() if isinstance(v, Tensor) else np.asarray(v)).astype(np.float64)
    if a.shape != shape:
        if a.size == (int(np.prod(shape)) if shape else 1):
            a = a.reshape(shape)
        else:
            raise ValueError(f"{name}.params[{key!r}] must have shape {shape}, got {tuple(a.shape)}")
    return a


def _check_cos(v: float, name: str) -> float:
    v = float(v)
    if not (-1.0 <= v < 1.0):
        raise ValueError(f"{name} is a cosine and must lie in [-1, 1), got {v}")
    return v


_PLANE_KEYS = {"normal": (3,), "d": (), "centroid": (3,)}
_CYL_KEYS = {"axis": (3,), "origin": (3,), "radius": (), "height": (2,), "ref": (3,)}


def _validate_entry(e: MapEntry, name: str) -> None:
    """Check an entry's fields (types, shapes, finiteness); raise ValueError/TypeError naming them."""
    if not isinstance(e.params, dict):
        raise TypeError(f"{name}.params must be a dict")
    cls = SurfaceClass.parse(e.cls)
    keys = None
    if "normal" in e.params:
        keys = _PLANE_KEYS
    elif "axis" in e.params:
        keys = _CYL_KEYS
    if keys is None:
        raise ValueError(f"{name}.params must hold plane (normal, d, centroid) or cylinder (axis, origin, radius, height, ref) parameters")
    if cls == SurfaceClass.PLANE and keys is not _PLANE_KEYS or cls == SurfaceClass.CYLINDER and keys is not _CYL_KEYS:
        raise ValueError(f"{name}.cls {cls} does not match its parameters")
    for k, shp in keys.items():
        if k not in e.params:
            raise ValueError(f"{name}.params is missing {k!r}")
        t = e.params[k]
        if not isinstance(t, Tensor) or t.dtype != _F64 or tuple(t.shape) != shp or not torch.isfinite(t).all():
            raise ValueError(f"{name}.params[{k!r}] must be a finite float64 tensor of shape {shp}")
    if not isinstance(e.hull, list) or not e.hull:
        raise ValueError(f"{name}.hull must be a non-empty list of Polygon3D")
    for j, p in enumerate(e.hull):
        if not isinstance(p, Polygon3D):
            raise TypeError(f"{name}.hull[{j}] must be a Polygon3D")
        for q in [p.outer] + list(p.holes):
            if not isinstance(q, Tensor) or q.dim() != 2 or q.shape[1] != 3 or q.shape[0] < 3 or not torch.isfinite(q).all():
                raise ValueError(f"{name}.hull[{j}] polygons must be finite (N>=3, 3) tensors")
    if e.color is not None and (not isinstance(e.color, Tensor) or e.color.shape != (3,) or not torch.isfinite(e.color).all()):
        raise ValueError(f"{name}.color must be None or a finite (3,) tensor")
    for k in ("weight", "area", "first_seen", "last_seen"):
        v = getattr(e, k)
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{name}.{k} must be a finite number")
    if not isinstance(e.n_fusions, int) or e.n_fusions < 0:
        raise ValueError(f"{name}.n_fusions must be an int >= 0")
