"""Segment contours: outer polygon with holes from a label mask (OpenCV ``findContours`` with
``RETR_CCOMP`` + ``approxPolyDP``), lifted to 3-D on the segment's primitive; polygon areas and
the exact visible area of a pixel region (Table 6.11's hull area error).

``findContours`` traces the *centres* of the boundary pixels, so the traced polygon of a
``w x h`` pixel rectangle spans only ``(w-1) x (h-1)`` pixels: half a pixel is lost all round
(for a 150 px segment about 15 % of its area). ``mask_polygons`` therefore offsets the thinned
polygons by ``edge_px`` pixels towards the pixel edges (outer contour outwards, holes inwards,
pyclipper's ``ClipperOffset`` with mitred corners). ``edge_px = 0.5`` makes the hull of an
axis-aligned pixel rectangle exact; for a 45 deg staircase the area-equivalent boundary lies only
``0.5/sqrt(2) = 0.35`` px outside the traced centres, and the 3x3 closing and unlabelled interior
pixels already enlarge a hull. The default ``0.25`` is the measured value at which the hulls of
the synthetic presets are unbiased against the exact visible areas (signed median -0.1 %, was
-0.9 % without the offset and +1.7 % with 0.5; ``docs/results_segmentation_speed.md``).

That default needs no polygon offset: the mask is traced at twice the resolution
(``cv2.resize``, nearest neighbour). Pixel ``u`` becomes the fine pixels ``2u`` and ``2u + 1``,
whose centres lie at ``u - 1/4`` and ``u + 1/4``, so the fine trace runs through the original
boundary pixel centres moved 1/4 px towards the pixel edges: outer contours outwards, holes into
the hole, convex and concave corners mitred. For axis-aligned boundaries that is exactly the
offset polygon. The thinning runs on the fine trace with the same tolerance in original pixels,
so thinned staircases can differ from the offset of the thinned coarse trace by a fraction of a
pixel; the hull areas of the synthetic presets agree within 0.1 percentage points
(``docs/results_segmentation_speed.md``, round 22). The trace costs per pixel of the mask's box,
the offset per polygon: the trace is the cheaper one for many small segments (Kinect frames), the
dearer one for a few large ones. Other ``edge_px`` values use the offset.

A large mask is not traced at twice the resolution; the contours of that trace are derived from
the mask's own trace instead (``CHAIN_APPROX_NONE``; :func:`.rings._fine_chains_kernel`, numba).
Each boundary pixel of the coarse chain becomes the run of its 2x2 fine pixels that the fine
border following visits: from the corner given by the step into the pixel to the corner given by
the step out of it. The fine chain then starts where the fine trace starts and is compressed as
``CHAIN_APPROX_SIMPLE`` compresses it. The polygons are the same as those of the 2x trace (tests
on random masks and on the masks of real frames), and the cost is that of a trace at the mask's
own resolution. ``label_polygons`` does this for all labels of a frame at once: their box masks
packed into one mosaic, one closing and one trace for all (what the description calls).
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = ["mask_polygons", "label_polygons", "offset_polygon", "lift_plane", "lift_cylinder", "lift_points", "polygon_area", "hull_area",
           "footprint_area"]

_K3 = np.ones((3, 3), np.uint8)  # the 3x3 closing's structuring element
#: masks of at least this many pixels (padded box) derive the 2x trace's contours from their own
#: trace (numba); smaller ones trace at 2x, which costs less there (the derivation's fixed cost;
#: ``benchmarks/bench_hull_trace.py``). Both give the same polygons.
_FINE_FROM_PX = 8000


def offset_polygon(poly: np.ndarray, delta: float, scale: float = 64.0) -> np.ndarray | None:
    """Offset a simple pixel polygon ``(N,2)`` by ``delta`` pixels (> 0 outwards, < 0 inwards;
    pyclipper, mitred joins). Returns the largest resulting polygon ``(M,2)`` float64, or ``None``
    when nothing is left."""
    import pyclipper

    if delta == 0:
        return np.asarray(poly, np.float64)
    p = np.asarray(poly)
    # integer pixel polygons (traced contours) scale exactly; others are rounded to the 1/scale grid
    ip = p.astype(np.int64) * int(scale) if (p.dtype.kind in "iu" and float(scale).is_integer()) else np.round(p.astype(np.float64) * scale).astype(np.int64)
    co = pyclipper.PyclipperOffset(2.0, 0.25 * scale)
    co.AddPath(ip.tolist(), pyclipper.JT_MITER, pyclipper.ET_CLOSEDPOLYGON)
    out = co.Execute(delta * scale)
    if not out:
        return None
    best = out[0] if len(out) == 1 else max(out, key=lambda q: abs(pyclipper.Area(q)))
    return np.asarray(best, np.float64) / scale


def mask_polygons(mask: np.ndarray, eps_px: float = 1.5, min_area_px: float = 4.0,
                  edge_px: float = 0.25) -> tuple[np.ndarray | None, list[np.ndarray]]:
    """Outer contour (largest) and its holes of a binary mask as ``(N,2)`` pixel ``(u, v)`` arrays,
    thinned by Douglas-Peucker with tolerance ``eps_px`` pixels, then moved by ``edge_px`` pixels
    from the boundary pixel centres towards the pixel edges (0.5 = onto the edges of axis-aligned
    boundaries; 0 keeps the traced centres, integer output; 0.25, the default, traces the mask at
    twice the resolution instead of offsetting, see the module doc). Holes smaller than
    ``min_area_px`` (px^2; the area of the traced hole polygon, with ``edge_px=0.25`` of the one
    already moved into the hole) are dropped."""
    import cv2

    # a 3x3 closing removes the one-pixel noise holes (and speeds up the contour bookkeeping); the
    # zero pad + zero border keep it from growing the region at the mask's edges
    m8 = mask.view(np.uint8) if (mask.dtype == np.bool_ and mask.flags.c_contiguous) else np.ascontiguousarray(mask.astype(np.uint8))
    m = cv2.copyMakeBorder(m8, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, _K3, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    f = 2 if edge_px == 0.25 else 1  # 1/4 px: the trace at twice the resolution (module doc)
    if f == 2:
        from . import rings as _rk

        if m.size >= _FINE_FROM_PX and _rk.available():  # the fine trace's contours from the coarse trace (module doc)
            got = _fine_polygons(m, eps_px, min_area_px)
            if got is not None:
                return got
        m = cv2.resize(m, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
    cs, hier = cv2.findContours(m, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE, offset=(-f, -f))
    if not cs:
        return None, []
    hier = hier[0]
    poly, holes = _pick(lambda i: cs[i], lambda i: cv2.contourArea(cs[i]), lambda i: len(cs[i]), hier,
                        np.flatnonzero(hier[:, 3] < 0).tolist(), f * eps_px, f * f * min_area_px)
    if f == 2:
        return _from_fine(poly, holes)
    if edge_px:
        p2 = offset_polygon(poly, edge_px)
        poly = p2 if p2 is not None else poly.astype(np.float64)
        holes = [q for q in (offset_polygon(h, -edge_px) for h in holes) if q is not None and len(q) >= 3]
    return poly, holes


def _fine_chains(cs, hier: np.ndarray, shifts: np.ndarray):
    """The 2x trace's chains of the coarse contours ``cs`` (``findContours`` with
    ``CHAIN_APPROX_NONE``; ``hier (K,4)``), each moved by ``shifts (K,2)``:
    ``(chains (Q,2) int32, offsets (K+1,), twice the areas (K,))``, or ``None`` when one could not
    be derived (:func:`.rings._fine_chains_kernel`)."""
    from . import rings as _rk

    chains, offs, area2, ok = _rk._fine_chains_kernel(np.concatenate(cs).reshape(-1, 2), np.fromiter(map(len, cs), np.int64, len(cs)),
                                                      hier, shifts)
    return (chains, offs, area2) if ok else None


def _pick(chain, area, size, hier: np.ndarray, outer: list, eps: float, min_area: float):
    """The polygons of one mask's trace: the largest of its outer contours ``outer`` (in the
    trace's order; the first of equal areas) and that contour's holes of at least ``min_area``
    with 4 points or more, thinned by Douglas-Peucker with tolerance ``eps`` (all in the trace's
    pixels). ``chain(i)``, ``area(i)``, ``size(i)``: contour ``i`` as ``(N,1,2)`` int32, its area
    and its point count; ``hier (K,4)``: the trace's hierarchy."""
    import cv2

    best = outer[0] if len(outer) == 1 else max(outer, key=area)
    poly = cv2.approxPolyDP(chain(best), eps, True)[:, 0, :]
    holes = []
    child = hier[best][2]
    while child >= 0:  # the holes of the chosen outer contour (siblings linked by 'next')
        if size(child) >= 4 and area(child) >= min_area:
            holes.append(cv2.approxPolyDP(chain(child), eps, True)[:, 0, :])
        child = hier[child][0]
    return poly, holes


def _from_fine(poly: np.ndarray, holes: list):
    """Polygons of the 2x trace in original pixels (fine pixel ``j`` -> ``j / 2 - 1/4``); holes of
    fewer than 3 thinned points are dropped."""
    return poly * 0.5 - 0.25, [h * 0.5 - 0.25 for h in holes if len(h) >= 3]


def _thinned(fine, hier: np.ndarray, outer: list, eps_px: float, min_area_px: float):
    """What :func:`mask_polygons` returns (``edge_px = 0.25``) from the fine chains ``fine`` of one
    mask (:func:`_fine_chains`) whose outer contours are ``outer``: :func:`_pick` on them with the
    2x trace's tolerance and hole area, in original pixels."""
    chains, offs, area2 = fine
    poly, holes = _pick(lambda i: chains[offs[i]:offs[i + 1]].reshape(-1, 1, 2), lambda i: 0.5 * area2[i],
                        lambda i: offs[i + 1] - offs[i], hier, outer, 2 * eps_px, 4 * min_area_px)
    return _from_fine(poly, holes)


def _fine_polygons(m: np.ndarray, eps_px: float, min_area_px: float):
    """:func:`mask_polygons` with ``edge_px = 0.25`` from the closed, padded mask ``m`` traced at
    its own resolution: the contours of the trace at twice the resolution are derived from that
    trace (:func:`_fine_chains`), then thinned and selected as there. ``None`` when a chain could
    not be derived (the caller traces at twice the resolution then)."""
    import cv2

    cs, hier = cv2.findContours(m, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if not cs:
        return None, []
    hier = hier[0]
    fine = _fine_chains(cs, hier, np.full((len(cs), 2), -2, np.int64))
    if fine is None:
        return None
    return _thinned(fine, hier, np.flatnonzero(hier[:, 3] < 0).tolist(), eps_px, min_area_px)


def label_polygons(key: np.ndarray, boxes, ids, eps_px: float = 1.5, min_area_px: float = 4.0) -> dict:
    """:func:`mask_polygons` (``edge_px = 0.25``) of the masks ``key[box] == k + 1`` of many labels
    at once: ``{k: (outer, holes)}`` in the coordinates of each label's box, the same arrays as
    ``mask_polygons(key[r0:r0 + h, c0:c0 + w] == k + 1, eps_px, min_area_px)``.

    Args:
        key: ``(H,W)`` integer label image (``k + 1`` for label ``k``).
        boxes: ``boxes[k] = (c0, r0, w, h)``, the box of label ``k`` (pixels).
        ids: the labels to trace.

    The masks are packed into one mosaic, each in a slot one pixel larger all round than its
    padded box, so that the 3x3 closing and the trace of one mask never reach another
    (foreground pixels of two masks lie at least 3 px apart). One closing and one trace at the
    mosaic's own resolution serve all masks; the contours of the 2x trace are derived
    (:func:`_fine_chains`) and assigned to their mask by their first point. A trace is local to
    its border, so each mask gets the contours it gets alone, in the same order. Without numba,
    or where a chain cannot be derived, each mask goes through :func:`mask_polygons`.
    """
    import cv2
    from . import rings as _rk

    ids = [int(k) for k in ids]
    if not ids:
        return {}
    bx = np.array([boxes[k] for k in ids], np.int64).reshape(-1, 4)

    def one_by_one():
        return {k: mask_polygons(key[r0:r0 + h, c0:c0 + w] == (k + 1), eps_px, min_area_px) for k, (c0, r0, w, h) in zip(ids, bx.tolist())}

    if not _rk.available():
        return one_by_one()
    sh, sw = bx[:, 3] + 3, bx[:, 2] + 3  # slot: the box, its 1 px pad all round, a 1 px gap
    Wm = max(int(key.shape[1]) + 3, int(sw.max()))
    pos = np.zeros((len(ids), 2), np.int64)
    x = y = shelf = 0
    for t, (h_, w_) in enumerate(zip(sh.tolist(), sw.tolist())):  # shelves, in label order
        if x + w_ > Wm:
            x, y, shelf = 0, y + shelf, 0
        pos[t] = (y, x)
        x, shelf = x + w_, max(shelf, h_)
    mos = _rk._pack_masks_kernel(np.ascontiguousarray(key), bx, np.array(ids, np.int64), pos, y + shelf, Wm)
    mos = cv2.morphologyEx(mos, cv2.MORPH_CLOSE, _K3, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    cs, hier = cv2.findContours(mos, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    out = {k: (None, []) for k in ids}
    if not cs:
        return out
    hier = hier[0]
    first = np.array([c[0, 0] for c in cs], np.int64)  # (x, y) of each contour's start
    inside = ((first[:, None, 1] >= pos[None, :, 0]) & (first[:, None, 1] < pos[None, :, 0] + sh[None])
              & (first[:, None, 0] >= pos[None, :, 1]) & (first[:, None, 0] < pos[None, :, 1] + sw[None]))
    tile = inside.argmax(1)
    fine = _fine_chains(cs, hier, -2 * (pos[tile][:, ::-1] + 1))  # fine points in each box's own frame
    if fine is None:
        return one_by_one()
    outer: dict = {}
    for i in np.flatnonzero(hier[:, 3] < 0).tolist():
        outer.setdefault(int(tile[i]), []).append(i)
    for t, o in outer.items():
        out[ids[t]] = _thinned(fine, hier, o, eps_px, min_area_px)
    return out


def polygon_area(poly: Tensor) -> Tensor:
    """Area ``()`` of a planar 3-D polygon ``(N,3)`` (or a 2-D one ``(N,2)``) by Newell's formula,
    ``|sum_i p_i x p_{i+1}| / 2``; same units squared. Differentiable."""
    if poly.shape[0] < 3:
        return poly.new_zeros(())
    if poly.shape[1] == 2:
        x, y = poly[:, 0], poly[:, 1]
        return 0.5 * (x * y.roll(-1) - x.roll(-1) * y).sum().abs()
    c = poly - poly.mean(0)  # centred: exact for planar polygons, better conditioned
    return 0.5 * torch.linalg.vector_norm(torch.linalg.cross(c, c.roll(-1, 0)).sum(0))


def hull_area(hull: Tensor | None, holes: list | None = None) -> Tensor | float:
    """Area of a segment's hull polygon minus its holes (m^2 for the lifted 3-D hulls)."""
    if hull is None:
        return 0.0
    a = polygon_area(hull)
    for h in holes or []:
        a = a - polygon_area(h)
    return a


def footprint_area(depth: Tensor, K: Tensor, normals: Tensor, mask: Tensor) -> Tensor:
    """Visible surface area (m^2) of the pixels ``mask (H,W)``: the sum of the pixel footprints
    ``z^2 / (fx fy) / |n . r|`` with the ray ``r = ((u-cx)/fx, (v-cy)/fy, 1)`` (z-component 1; with a
    *unit* ray the footprint needs an extra factor ``cos`` of the ray to the optical axis). Exact for
    a fronto-parallel plane, the midpoint rule of the area integral otherwise.

    Args:
        depth: ``(H,W)`` metres; K: ``(3,3)``; normals: ``(3,H,W)`` unit surface normals; mask:
            ``(H,W)`` bool.
    """
    H, W = depth.shape
    dt = depth.dtype
    v, u = torch.meshgrid(torch.arange(H, dtype=dt, device=depth.device), torch.arange(W, dtype=dt, device=depth.device),
                          indexing="ij")
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    ndr = (normals[0] * x + normals[1] * y + normals[2]).abs()
    m = mask & (depth > 0) & (ndr > 1e-6)
    a = depth * depth / (K[0, 0] * K[1, 1]) / torch.where(m, ndr, torch.ones_like(ndr))
    return torch.where(m, a, torch.zeros_like(a)).sum()


def _rays(uv: np.ndarray, K: Tensor, dtype, device) -> Tensor:
    uvt = torch.as_tensor(uv, dtype=dtype, device=device)
    x = (uvt[:, 0] - K[0, 2]) / K[0, 0]
    y = (uvt[:, 1] - K[1, 2]) / K[1, 1]
    return torch.stack([x, y, torch.ones_like(x)], -1)


def lift_plane(uv: np.ndarray, K: Tensor, normal: Tensor, d: Tensor) -> Tensor:
    """Intersect the pixel rays of ``uv (N,2)`` with the plane ``n . x + d = 0`` -> ``(N,3)``:
    one plane (``normal (3,)``, ``d ()``) or one per ray (``(N,3)``, ``(N,)``)."""
    r = _rays(uv, K, normal.dtype, normal.device)
    den = (r * normal).sum(-1)
    den = torch.where(den.abs() < 1e-9, torch.full_like(den, -1e-9), den)
    return r * (-d / den)[:, None]


def lift_cylinder(uv: np.ndarray, K: Tensor, axis: Tensor, origin: Tensor, radius: Tensor) -> Tensor:
    """Intersect the pixel rays of ``uv (N,2)`` with cylinders (unit ``axis (N,3)``, ``origin
    (N,3)`` on the axis, ``radius (N,)``; one per ray) -> ``(N,3)``, the nearer intersection (the
    face the camera sees). A ray that misses its cylinder (a vertex on the silhouette, moved
    outwards by the hull's edge offset) takes the point of the surface nearest to the ray's closest
    approach to the axis. Differentiable in the cylinder parameters."""
    r = _rays(uv, K, axis.dtype, axis.device)  # (N,3), z-component 1
    ra = (r * axis).sum(-1, keepdim=True)
    oa = (origin * axis).sum(-1, keepdim=True)
    w = r - ra * axis  # the rays' and the origins' components across the axis
    q = origin - oa * axis
    A = (w * w).sum(-1).clamp_min(1e-18)
    B = (w * q).sum(-1)
    C = (q * q).sum(-1) - radius * radius
    disc = B * B - A * C
    sq = disc.clamp_min(0).sqrt()
    t = (B - sq) / A  # the nearer root; at the closest approach when it misses
    t = torch.where(t > 0, t, (B + sq) / A)  # (a camera inside the cylinder: the root in front of it)
    p = t[:, None] * r
    po = p - origin
    perp = po - (po * axis).sum(-1, keepdim=True) * axis
    pn = torch.linalg.vector_norm(perp, dim=-1, keepdim=True).clamp_min(1e-12)
    on = p - perp + radius[:, None] * perp / pn  # radially onto the surface (the intersection itself when there is one)
    return torch.where((disc >= 0)[:, None], p, on)


def lift_points(uv: np.ndarray, points: Tensor, labels: np.ndarray | None = None, ids: np.ndarray | None = None) -> Tensor:
    """3-D points ``(N,3)`` of the pixels nearest to ``uv (N,2)`` (pixel coordinates, rounded and
    clipped to the image) from a ``(3,H,W)`` point image.

    With ``labels (H,W)`` and ``ids (N,)``: each vertex takes the point of the nearest pixel of label
    ``ids[i]`` in the 3x3 neighbourhood of its rounded pixel (that pixel when it is of the label; the
    rounded pixel when none is). A contour vertex of a segment lies up to half a pixel outside its
    pixels (the edge offset), and the mask's closing adds pixels of other segments or without depth:
    their points are not the segment's (a point without depth is the camera centre)."""
    H, W = points.shape[-2:]
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    u = np.clip(np.rint(uv[:, 0]), 0, W - 1).astype(np.int64)
    v = np.clip(np.rint(uv[:, 1]), 0, H - 1).astype(np.int64)
    if labels is not None and uv.shape[0]:
        ids = np.asarray(ids).reshape(-1)
        best = np.where(labels[v, u] == ids, 0.0, np.inf)  # the rounded pixel first
        bu, bv = u.copy(), v.copy()
        for dv in (-1, 0, 1):
            for du in (-1, 0, 1):
                uu, vv = np.clip(u + du, 0, W - 1), np.clip(v + dv, 0, H - 1)
                d = (uu - uv[:, 0]) ** 2 + (vv - uv[:, 1]) ** 2
                take = (labels[vv, uu] == ids) & (d < best)
                bu, bv, best = np.where(take, uu, bu), np.where(take, vv, bv), np.where(take, d, best)
        u, v = bu, bv
    ut = torch.as_tensor(u, dtype=torch.long, device=points.device)
    vt = torch.as_tensor(v, dtype=torch.long, device=points.device)
    return points[:, vt, ut].T
