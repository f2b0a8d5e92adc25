"""Small analytic plane / cylinder scenes with exact ground truth, for refinement tests, evaluation
and learning examples (self-contained ray caster; the general renderer is
:mod:`env3d_torch.data.scene`).

Geometry is built in a world frame (x right, y down, z forward) seen by a camera at the origin
tilted down by ``tilt`` radians; ground-truth parameters are returned in the *camera* frame in
the conventions of :class:`~env3d_torch.Segment` params.

Also the closed-form per-segment description of SPEC 4.6 step 6 (:func:`closed_form_segmentation`):
plane normal from the PCA of the point normals (6.56), ``d`` from the centroid (6.57); cylinder
axis from the normals' scatter and an algebraic circle fit of the points projected along it.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
from torch import Tensor

from ..types import Segment, SegmentationResult, SurfaceClass
from .cylinder import cylinder_axis_from_normals, fit_cylinder
from .losses import KINECT_SIGMA
from .plane import orient_towards_camera, weighted_mean

__all__ = ["kinect_K", "render_primitives", "random_scene", "structured_light_noise", "closed_form_segmentation",
           "bleed_labels", "point_normals"]


def kinect_K(H: int = 480, W: int = 640, dtype=torch.float64) -> Tensor:
    """Kinect intrinsics (fx = fy = 525 at 640x480) scaled to ``H x W``: ``(3, 3)``."""
    f = 525.0 * W / 640.0
    return torch.tensor([[f, 0, (W - 1) / 2], [0, 525.0 * H / 480.0, (H - 1) / 2], [0, 0, 1]], dtype=dtype)


def _rays(K: Tensor, H: int, W: int) -> Tensor:
    v, u = torch.meshgrid(torch.arange(H, dtype=K.dtype), torch.arange(W, dtype=K.dtype), indexing="ij")
    return torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)], -1)  # (H,W,3)


def render_primitives(K: Tensor, H: int, W: int, prims: Sequence[dict]) -> tuple[Tensor, Tensor]:
    """Ray-cast camera-frame primitives.

    Args:
        K: ``(3, 3)`` intrinsics.
        prims: dicts ``{"cls": "plane", "normal", "d", optional "center", "u", "v", "half": (2,)}``
            (a rectangle when ``center``/``u``/``v``/``half`` are given, else infinite) or
            ``{"cls": "cylinder", "axis", "origin", "radius", "height": (h0, h1)}``.

    Returns:
        ``depth (H, W)`` float64 metres (0 = no hit) and ``labels (H, W)`` int64 (index into
        ``prims``, -1 = none).
    """
    r = _rays(K.to(torch.float64), H, W)
    t = torch.full((H, W), math.inf, dtype=torch.float64)
    lab = torch.full((H, W), -1, dtype=torch.long)
    for k, p in enumerate(prims):
        if p["cls"] == "plane":
            n = torch.as_tensor(p["normal"], dtype=torch.float64)
            den = r @ n
            tt = -float(p["d"]) / torch.where(den.abs() > 1e-12, den, torch.full_like(den, 1e-12))
            ok = (den.abs() > 1e-12) & (tt > 1e-6)
            if "center" in p:
                x = tt[..., None] * r - torch.as_tensor(p["center"], dtype=torch.float64)
                hu, hv = p["half"]
                ok &= ((x @ torch.as_tensor(p["u"], dtype=torch.float64)).abs() <= hu)
                ok &= ((x @ torch.as_tensor(p["v"], dtype=torch.float64)).abs() <= hv)
        else:
            a = torch.as_tensor(p["axis"], dtype=torch.float64)
            o = torch.as_tensor(p["origin"], dtype=torch.float64)
            R = float(p["radius"])
            rp = r - (r @ a)[..., None] * a
            op = o - (o @ a) * a
            A = (rp * rp).sum(-1)
            Bq = -2 * (rp @ op)
            C = float(op @ op) - R * R
            disc = Bq * Bq - 4 * A * C
            tt = (-Bq - torch.sqrt(disc.clamp_min(0))) / (2 * A.clamp_min(1e-30))
            h = (tt[..., None] * r - o) @ a
            h0, h1 = p["height"]
            ok = (disc > 0) & (tt > 1e-6) & (h >= h0) & (h <= h1)
        better = ok & (tt < t)
        t = torch.where(better, tt, t)
        lab = torch.where(better, torch.full_like(lab, k), lab)
    depth = torch.where(torch.isfinite(t), t, torch.zeros_like(t))  # rays have z = 1: t is depth
    return depth, lab


def structured_light_noise(z: Tensor, scale: float = 1.0, generator: torch.Generator | None = None,
                           quant: float = 5000.0) -> Tensor:
    """Kinect noise: ``z + N(0, (scale * 1.425e-3 z^2)^2)``, quantised to ``1/quant`` m; 0 stays 0."""
    zn = z + torch.randn(z.shape, generator=generator, dtype=z.dtype) * (scale * KINECT_SIGMA) * z * z
    if quant:
        zn = torch.round(zn * quant) / quant
    return torch.where(z > 0, zn, torch.zeros_like(zn))


def _rx(a: float) -> Tensor:
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[1, 0, 0], [0, c, s], [0, -s, c]], dtype=torch.float64)


def _unit(v) -> Tensor:
    v = torch.as_tensor(v, dtype=torch.float64)
    return v / v.norm()


def random_scene(rng: np.random.Generator, H: int = 240, W: int = 320, n_cyl: int | None = None,
                 max_axis_tilt: float = 0.35) -> list[dict]:
    """A random indoor scene in the camera frame: floor, back wall, optional side wall, a tilted
    board (rectangle) and 1-2 finite cylinders (radius 3-15 cm, axis up to ``max_axis_tilt`` rad
    from vertical), camera tilted down 5-25 degrees.

    Returns:
        list of primitive dicts for :func:`render_primitives` (camera frame, GT params).
    """
    tilt = math.radians(rng.uniform(5, 25))
    Rcw = _rx(tilt).T  # x_c = Rcw x_w  (x_w = Rx x_c)
    prims = []

    def plane_w(n_w, d, **rect):
        n_c = Rcw @ _unit(n_w)
        p = {"cls": "plane", "normal": n_c, "d": float(d)}
        if rect:
            p.update(center=Rcw @ torch.as_tensor(rect["center"], dtype=torch.float64), u=Rcw @ _unit(rect["u"]),
                     v=Rcw @ _unit(rect["v"]), half=rect["half"])
        return p

    floor_y = rng.uniform(0.6, 1.0)
    wall_z = rng.uniform(2.2, 3.5)
    prims.append(plane_w([0, -1, 0], floor_y))  # -y . x + floor_y = 0 -> y = floor_y; normal up (towards camera)
    prims.append(plane_w([0, 0, -1], wall_z))
    if rng.uniform() < 0.6:
        sx = rng.choice([-1.0, 1.0]) * rng.uniform(0.9, 1.5)
        prims.append(plane_w([-np.sign(sx), 0, 0], abs(sx)))
    # a tilted board
    bn = _unit([rng.uniform(-0.5, 0.5), rng.uniform(-0.4, 0.2), -1.0])
    bc = torch.tensor([rng.uniform(-0.6, 0.6), rng.uniform(-0.3, 0.2), rng.uniform(1.6, 2.1)], dtype=torch.float64)
    bu = _unit(torch.linalg.cross(bn, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)))
    bv = torch.linalg.cross(bn, bu)
    prims.append(plane_w(bn, -float(bn @ bc), center=bc, u=bu, v=bv, half=(rng.uniform(0.15, 0.3), rng.uniform(0.1, 0.25))))
    n_cyl = int(rng.integers(1, 3)) if n_cyl is None else n_cyl
    for k in range(n_cyl):
        rad = rng.uniform(0.03, 0.15)
        cx = rng.uniform(-0.5, 0.5) + (0.5 * k - 0.25 if n_cyl > 1 else 0.0)
        cz = rng.uniform(1.1, 1.8)
        ang = rng.uniform(0, max_axis_tilt)
        phi = rng.uniform(0, 2 * math.pi)
        a_w = _unit([math.sin(ang) * math.cos(phi), -math.cos(ang), math.sin(ang) * math.sin(phi)])
        base = torch.tensor([cx, floor_y, cz], dtype=torch.float64)  # foot point on the floor
        hgt = rng.uniform(0.3, 0.6)
        prims.append({"cls": "cylinder", "axis": Rcw @ a_w, "origin": Rcw @ base, "radius": rad,
                      "height": (0.0, hgt / max(-float(a_w[1]), 0.5))})
    return prims


def bleed_labels(labels: Tensor, px: int = 1, depth: Tensor | None = None, dz: float = 0.03) -> Tensor:
    """Grow segments by up to ``px`` pixels into neighbouring segments, simulating the border
    errors of a real segmenter. With ``depth (H, W)`` a pixel only takes a neighbour's label when
    their depths differ by less than ``dz`` metres (no bleeding across depth jumps).
    ``labels (H, W)`` int64; a loop over the ``(2 px + 1)^2`` offsets, not over pixels."""
    if px <= 0:
        return labels
    out = labels.clone()
    H, W = labels.shape
    for dy in range(-px, px + 1):
        for dx in range(-px, px + 1):
            if dx == 0 and dy == 0:
                continue
            nb = torch.roll(labels, (dy, dx), (0, 1))
            take = (nb > out) & (nb >= 0)
            if depth is not None:
                zn = torch.roll(depth, (dy, dx), (0, 1))
                take &= ((zn - depth).abs() < dz) & (depth > 0)
            out = torch.where(take, nb, out)
    return out


def point_normals(points: Tensor, valid: Tensor) -> Tensor:
    """Normals ``(B, 3, H, W)`` for the closed-form baseline: the project's ``env3d_torch.normals``
    when available, else central differences of box-filtered points."""
    try:
        from .. import normals as _nm

        n, _ = _nm.normals(points)
        return n
    except Exception:  # noqa: BLE001 - fallback keeps this helper usable on its own
        P = torch.nn.functional.avg_pool2d(points, 5, 1, 2)
        dx = torch.zeros_like(P)
        dy = torch.zeros_like(P)
        dx[..., :, 1:-1] = P[..., :, 2:] - P[..., :, :-2]
        dy[..., 1:-1, :] = P[..., 2:, :] - P[..., :-2, :]
        n = torch.linalg.cross(dx, dy, dim=1)
        n = n / n.norm(dim=1, keepdim=True).clamp_min(1e-12)
        n = torch.where(((n * points).sum(1, keepdim=True) > 0), -n, n)
        return n * valid


def closed_form_segmentation(frames, labels: Tensor, classes: Sequence[Sequence[str]], normals: Tensor | None = None,
                             min_pixels: int = 50) -> list[SegmentationResult]:
    """SPEC 4.6 step 6 closed-form descriptions of labelled segments (the baseline the refinement
    must beat).

    Args:
        frames: :class:`~env3d_torch.Frames` batch.
        labels: ``(B, H, W)`` int64 segment ids.
        classes: per frame, the class name (``"plane"``/``"cylinder"``) of each id.
        normals: optional ``(B, 3, H, W)`` point normals (default :func:`point_normals`).

    Returns:
        ``B`` :class:`SegmentationResult`.
    """
    from ..camera import unproject

    pts = unproject(frames)
    nrm = point_normals(pts, frames.valid) if normals is None else normals
    out = []
    for b in range(frames.B):
        segs = []
        lab = labels[b]
        for sid, cname in enumerate(classes[b]):
            m = (lab == sid) & frames.valid[b, 0] & (nrm[b].norm(dim=0) > 0.5)
            n_pix = int(m.sum())
            if n_pix < min_pixels:
                continue
            P = pts[b].permute(1, 2, 0)[m]
            N = nrm[b].permute(1, 2, 0)[m]
            c = weighted_mean(P)
            if cname == "plane":
                # (6.56): principal direction of the normals, oriented to the camera; (6.57) d = -n.c
                M = N.T @ N / N.shape[0]
                n = orient_towards_camera(torch.linalg.eigh(M)[1][:, 2], c)
                params = {"normal": n, "d": -(n @ c)}
                cls = SurfaceClass.PLANE
            else:
                ax, _ = cylinder_axis_from_normals(N)
                params = fit_cylinder(P, axis=ax)
                cls = SurfaceClass.CYLINDER
            segs.append(Segment(id=sid, cls=cls, n_pixels=n_pix, centroid=c, params=params))
        out.append(SegmentationResult(labels=lab.clone(), segments=segs))
    return out
