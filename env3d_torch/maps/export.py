"""Export of the geometric map: JSON, triangle meshes (PLY / GLB / OBJ via Open3D) and a PNG.

* JSON: ``{"format": "env3d-geometric-map", "format_version": 1, "version": V, "entries": [...]}``
  with one object per entry (id, class name, parameters, hull polygons with holes, colour,
  weight, fusions, area, timestamps, version); floats rounded to ``decimals`` (default 0.1 mm).
* Mesh: plane polygons (with holes) are triangulated in their 2-D plane frame with
  ``mapbox_earcut`` when installed (else a Delaunay triangulation of the vertices filtered by a
  raster of the polygon); cylinders become a band of quads over the unrolled ``(r * beta, h)``
  grid, kept where the unrolled hull covers it, rolled back onto the surface.
* PNG: an offscreen orthographic rendering with OpenCV (painter's algorithm, Lambert shading,
  entry ids written at their centroids), for operators without a 3-D viewer.
"""
from __future__ import annotations

import json
import math
import pathlib
from typing import Any, Sequence

import numpy as np
import torch

from ..types import SurfaceClass
from .geometric_map import GeometricMap, MapEntry, Polygon3D, _validate_entry, plane_basis

__all__ = [
    "entry_to_dict", "entry_from_dict", "map_to_dict", "map_to_json", "map_from_json",
    "triangulate_polygon", "map_to_mesh", "write_mesh", "render_png",
]

_F64 = torch.float64
_PALETTE = {
    SurfaceClass.PLANE: (0.55, 0.70, 0.90),
    SurfaceClass.CYLINDER: (0.95, 0.60, 0.25),
}


# ============================================================================ JSON
def _r(x: Any, decimals: int | None):
    a = np.asarray(x, dtype=np.float64)
    if decimals is not None:
        a = np.round(a, decimals)
    return a.tolist()


def entry_to_dict(e: MapEntry, decimals: int | None = None) -> dict:
    """Plain-Python dict of an entry (JSON-serialisable)."""
    return {
        "id": int(e.id),
        "cls": str(SurfaceClass(e.cls)),
        "params": {k: _r(v, decimals) for k, v in e.params.items()},
        "hull": [{"outer": _r(p.outer, decimals), "holes": [_r(h, decimals) for h in p.holes]} for p in e.hull],
        "color": None if e.color is None else _r(e.color, 3),
        "weight": float(e.weight),
        "n_fusions": int(e.n_fusions),
        "area": float(e.area),
        "first_seen": float(e.first_seen),
        "last_seen": float(e.last_seen),
        "version": int(e.version),
    }


def entry_from_dict(d: dict, name: str = "entry") -> MapEntry:
    """Inverse of :func:`entry_to_dict`; validates and raises ValueError naming the field."""
    if not isinstance(d, dict):
        raise ValueError(f"{name} must be an object")
    try:
        params = {k: torch.tensor(v, dtype=_F64) for k, v in d["params"].items()}
        hull = [Polygon3D(torch.tensor(p["outer"], dtype=_F64).reshape(-1, 3),
                          [torch.tensor(h, dtype=_F64).reshape(-1, 3) for h in p.get("holes", [])]) for p in d["hull"]]
        col = d.get("color")
        e = MapEntry(
            id=int(d["id"]), cls=SurfaceClass.parse(d["cls"]), params=params, hull=hull,
            color=None if col is None else torch.tensor(col, dtype=_F64).reshape(3),
            weight=float(d.get("weight", 0.0)), n_fusions=int(d.get("n_fusions", 1)), area=float(d.get("area", 0.0)),
            first_seen=float(d.get("first_seen", 0.0)), last_seen=float(d.get("last_seen", 0.0)),
            version=int(d.get("version", 0)),
        )
    except (KeyError, TypeError, ValueError, RuntimeError) as ex:
        raise ValueError(f"{name}: malformed entry ({type(ex).__name__}: {ex})") from None
    _validate_entry(e, name)
    return e


def map_to_dict(m: GeometricMap, decimals: int | None = None) -> dict:
    return {
        "format": "env3d-geometric-map",
        "format_version": 1,
        "version": int(m.version),
        "entries": [entry_to_dict(e, decimals) for e in m.entries],
    }


def map_to_json(m: GeometricMap, path=None, indent: int | None = None, decimals: int = 4) -> str:
    """JSON text of the map; also written to ``path`` when given."""
    text = json.dumps(map_to_dict(m, decimals), indent=indent, separators=None if indent else (",", ":"))
    if path is not None:
        p = pathlib.Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return text


def map_from_json(text: str, **kwargs) -> GeometricMap:
    """Rebuild a map from :func:`map_to_json` output (``kwargs`` go to :class:`GeometricMap`)."""
    try:
        d = json.loads(text)
    except (TypeError, json.JSONDecodeError) as ex:
        raise ValueError(f"text: not valid JSON ({ex})") from None
    if not isinstance(d, dict) or d.get("format") != "env3d-geometric-map":
        raise ValueError("text: not an env3d geometric map (format field missing)")
    m = GeometricMap(**kwargs)
    entries = [entry_from_dict(x, f"entries[{i}]") for i, x in enumerate(d.get("entries", []))]
    m.version = int(d.get("version", 0))
    for e in entries:
        m._put(e, hull_changed=True)
    return m


# ============================================================================ triangulation
def triangulate_polygon(outer: np.ndarray, holes: Sequence[np.ndarray] = ()) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate a 2-D polygon with holes.

    Args:
        outer: ``(N, 2)``; holes: list of ``(M, 2)``.

    Returns:
        vertices ``(V, 2)`` float64 and triangles ``(T, 3)`` int64 indices into them.
    """
    rings = [np.asarray(outer, dtype=np.float64)] + [np.asarray(h, dtype=np.float64) for h in holes]
    rings = [r for r in rings if r.shape[0] >= 3]
    if not rings:
        return np.zeros((0, 2)), np.zeros((0, 3), dtype=np.int64)
    V = np.concatenate(rings)
    try:
        import mapbox_earcut as earcut

        ends = np.cumsum([r.shape[0] for r in rings]).astype(np.uint32)
        tri = np.asarray(earcut.triangulate_float64(V, ends), dtype=np.int64).reshape(-1, 3)
        return V, tri
    except ImportError:
        pass
    from scipy.spatial import Delaunay

    if V.shape[0] < 3:
        return V, np.zeros((0, 3), dtype=np.int64)
    tri = Delaunay(V).simplices.astype(np.int64)
    cen = V[tri].mean(1)
    keep = _inside(cen, [(rings[0], rings[1:])])
    return V, tri[keep]


def _inside(q: np.ndarray, polys: list, res: float | None = None) -> np.ndarray:
    """Which 2-D points ``q (P, 2)`` lie inside ``[(outer, holes)]`` (raster lookup with OpenCV)."""
    import cv2

    pts = np.concatenate([o for o, _ in polys])
    lo, hi = pts.min(0), pts.max(0)
    ext = float((hi - lo).max())
    if res is None:
        res = max(ext / 1024.0, 1e-4)
    Wd = int(math.ceil((hi[0] - lo[0]) / res)) + 3
    Hd = int(math.ceil((hi[1] - lo[1]) / res)) + 3
    mask = np.zeros((Hd, Wd), np.uint8)
    to = lambda r: np.round((r - lo) / res + 1).astype(np.int32).reshape(-1, 1, 2)
    for o, hs in polys:
        cv2.fillPoly(mask, [to(o)], 1)
        for h in hs:
            cv2.fillPoly(mask, [to(h)], 0)
    ij = np.round((q - lo) / res + 1).astype(np.int64)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < Wd) & (ij[:, 1] >= 0) & (ij[:, 1] < Hd)
    out = np.zeros(q.shape[0], bool)
    out[ok] = mask[ij[ok, 1], ij[ok, 0]] > 0
    return out


def _entry_mesh(e: MapEntry, m: GeometricMap | None) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(V, 3)`` and triangles ``(T, 3)`` of one entry."""
    p = e.params
    Vs, Ts, off = [], [], 0
    if "normal" in p:
        n = p["normal"].numpy()
        o = -float(p["d"]) * n
        u, v = plane_basis(n)
        B = np.stack([u, v], 1)
        for poly in e.hull:
            V2, T = triangulate_polygon((poly.outer.numpy() - o) @ B, [(h.numpy() - o) @ B for h in poly.holes])
            Vs.append(o + V2 @ B.T)
            Ts.append(T + off)
            off += V2.shape[0]
    elif "axis" in p:
        a, oo, r, ref = p["axis"].numpy(), p["origin"].numpy(), float(p["radius"]), p["ref"].numpy()
        y = np.cross(a, ref)
        gm = m if m is not None else GeometricMap()
        sets = gm._unroll([e.hull], p["axis"], p["origin"], p["radius"], p["ref"])
        from .geometric_map import _S

        polys = [(np.asarray(q, np.float64) / _S, []) for q in sets[0] if len(q) >= 3]
        if not polys:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
        allp = np.concatenate([q for q, _ in polys])
        b0, b1 = allp[:, 0].min(), allp[:, 0].max()
        h0, h1 = allp[:, 1].min(), allp[:, 1].max()
        nb = max(2, int(math.ceil((b1 - b0) / (r * 0.1))) + 1)
        nh = max(2, int(math.ceil((h1 - h0) / max(r * 0.2, 0.01))) + 1)
        bb, hh = np.meshgrid(np.linspace(b0, b1, nb), np.linspace(h0, h1, nh))
        beta = bb / r
        V = oo + r * (np.cos(beta)[..., None] * ref + np.sin(beta)[..., None] * y) + hh[..., None] * a
        V = V.reshape(-1, 3)
        ii, jj = np.meshgrid(np.arange(nh - 1), np.arange(nb - 1), indexing="ij")
        i00 = (ii * nb + jj).ravel()
        quads = np.stack([i00, i00 + 1, i00 + nb + 1, i00 + nb], 1)
        cb = (bb[:-1, :-1] + bb[1:, 1:]).ravel() / 2
        ch = (hh[:-1, :-1] + hh[1:, 1:]).ravel() / 2
        keep = _inside_union(np.stack([cb, ch], 1), sets[0])
        quads = quads[keep]
        T = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
        Vs.append(V)
        Ts.append(T)
    if not Vs:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return np.concatenate(Vs), np.concatenate(Ts).astype(np.int64)


from .geometric_map import _nxt  # noqa: E402


def _shoelace_sign(q: np.ndarray) -> float:
    x, y = q[:, 0], q[:, 1]
    return float(np.dot(x, _nxt(y)) - np.dot(y, _nxt(x)))


def _inside_union(q: np.ndarray, paths: list) -> np.ndarray:
    """Point-in-polygon for clipper paths (positive = outer, negative = hole), raster lookup."""
    from .geometric_map import _S

    outers = [np.asarray(p, np.float64) / _S for p in paths if _shoelace_sign(np.asarray(p, np.float64)) > 0]
    holes = [np.asarray(p, np.float64) / _S for p in paths if _shoelace_sign(np.asarray(p, np.float64)) <= 0]
    if not outers:
        return np.zeros(q.shape[0], bool)
    inside = _inside(q, [(o, []) for o in outers])
    if holes:
        inside &= ~_inside(q, [(h, []) for h in holes])
    return inside


def map_to_mesh(m: GeometricMap):
    """The map as one ``open3d.geometry.TriangleMesh`` with per-vertex entry colours."""
    import open3d as o3d

    Vs, Ts, Cs, off = [], [], [], 0
    for e in m.entries:
        V, T = _entry_mesh(e, m)
        if T.shape[0] == 0:
            continue
        col = np.asarray(e.color.numpy() if e.color is not None else _PALETTE.get(SurfaceClass(e.cls), (0.7, 0.7, 0.7)))
        Vs.append(V)
        Ts.append(T + off)
        Cs.append(np.repeat(col[None], V.shape[0], 0))
        off += V.shape[0]
    mesh = o3d.geometry.TriangleMesh()
    if Vs:
        mesh.vertices = o3d.utility.Vector3dVector(np.concatenate(Vs))
        mesh.triangles = o3d.utility.Vector3iVector(np.concatenate(Ts).astype(np.int32))
        mesh.vertex_colors = o3d.utility.Vector3dVector(np.clip(np.concatenate(Cs), 0, 1))
        mesh.compute_vertex_normals()
    return mesh


def write_mesh(m: GeometricMap, path) -> pathlib.Path:
    """Write :func:`map_to_mesh` to ``path`` (``.ply``, ``.glb``, ``.obj``, ... via Open3D)."""
    import open3d as o3d

    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh = map_to_mesh(m)
    if len(mesh.triangles) == 0:
        # Open3D refuses empty meshes for some formats: write a degenerate one-vertex mesh
        mesh.vertices = o3d.utility.Vector3dVector(np.zeros((3, 3)))
        mesh.triangles = o3d.utility.Vector3iVector(np.array([[0, 1, 2]], np.int32))
    if not o3d.io.write_triangle_mesh(str(path), mesh):
        raise OSError(f"path: Open3D could not write {path}")
    return path


# ============================================================================ picture
def render_png(
    m: GeometricMap,
    path,
    size: tuple[int, int] = (960, 720),
    view: Sequence[float] = (0.4, -0.8, -1.0),
    up: Sequence[float] = (0.0, -1.0, 0.0),
    labels: bool | int = 40,
) -> pathlib.Path:
    """Render the map orthographically to a PNG with OpenCV.

    Args:
        path: output file.
        size: ``(width, height)`` pixels.
        view: direction from the scene towards the viewer (world frame; the default looks from
            behind and above a camera-like world: x right, y down, z forward).
        up: world up (drawn upwards in the picture).
        labels: write entry ids at the centroids of the ``labels`` largest entries (``True``:
            all, ``False`` / ``0``: none).
    """
    import cv2

    W, H = int(size[0]), int(size[1])
    img = np.full((H, W, 3), 255, np.uint8)
    d = np.asarray(view, np.float64)
    d /= np.linalg.norm(d)
    upv = np.asarray(up, np.float64)
    x = np.cross(upv, d)
    if np.linalg.norm(x) < 1e-9:
        x = plane_basis(d)[0]
    x /= np.linalg.norm(x)
    y = np.cross(d, x)  # picture up
    tris, cols, cents = [], [], []
    for e in m.entries:
        V, T = _entry_mesh(e, m)
        if T.shape[0] == 0:
            continue
        base = np.asarray(e.color.numpy() if e.color is not None else _PALETTE.get(SurfaceClass(e.cls), (0.7, 0.7, 0.7)))
        P = V[T]  # (T, 3, 3)
        nrm = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True).clip(1e-12)
        shade = 0.35 + 0.65 * np.abs(nrm @ d)
        tris.append(P)
        cols.append(base[None] * shade[:, None])
        cents.append((e.area, e.id, V.mean(0)))
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if tris:
        P = np.concatenate(tris)
        C = np.concatenate(cols)
        u = P @ x
        v = P @ y
        z = (P @ d).mean(1)
        lo = np.array([u.min(), v.min()])
        hi = np.array([u.max(), v.max()])
        s = 0.92 * min(W / max(hi[0] - lo[0], 1e-9), H / max(hi[1] - lo[1], 1e-9))
        c0 = (lo + hi) / 2
        px = np.stack([(u - c0[0]) * s + W / 2, H / 2 - (v - c0[1]) * s], -1)
        order = np.argsort(z)  # far (small z towards viewer) first
        pts = np.round(px * 16).astype(np.int32)
        for i in order:
            bgr = tuple(int(255 * c) for c in C[i][::-1].clip(0, 1))
            cv2.fillConvexPoly(img, pts[i], bgr, lineType=cv2.LINE_AA, shift=4)
        nlab = len(cents) if labels is True else int(labels)
        if nlab > 0:
            for _, eid, cen in sorted(cents, key=lambda c: -c[0])[:nlab]:
                q = ((cen @ x - c0[0]) * s + W / 2, H / 2 - (cen @ y - c0[1]) * s)
                cv2.putText(img, str(eid), (int(q[0]), int(q[1])), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"path: could not write {path}")
    return path
