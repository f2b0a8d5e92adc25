"""Analytic scene primitives and a batched pure-torch ray caster with exact labels.

World frame: x right, y DOWN (gravity +y), z forward -- the camera frame of a camera at the
identity pose. All lengths in metres. Every primitive is intersected analytically for all
pixels at once (float64 internally); a Python loop runs over primitives only.

Instances: every analytic surface gets one instance id (a plane, a rectangle, each face of a box,
the side and each cap of a cylinder, a sphere); the primitive index is its *group* id.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from .._checks import check_int, check_positive
from ..camera import pixel_rays
from ..types import SurfaceClass

__all__ = [
    "Rect", "Plane", "Box", "Cylinder", "Sphere", "Scene", "Rendered", "render", "render_scene", "default_K",
    "look_at", "rot_x", "rot_y", "rot_z",
]

_EPS_T = 1e-6  # minimum ray parameter (m) counted as a hit in front of the camera
_CHUNK_PIXELS = 1 << 19  # render() works on at most this many rays at once (whole frames)
_F64 = torch.float64


# --------------------------------------------------------------------------- small helpers
def _vnorm(x: Tensor, dim: int, keepdim: bool = False) -> Tensor:
    """Euclidean norm along ``dim`` (sqrt of a sum of squares: much faster than ``linalg.vector_norm``
    over the channel dim of ``(B,3,H,W)`` on CPU)."""
    return torch.sqrt((x * x).sum(dim, keepdim=keepdim))


def default_K(H: int = 480, W: int = 640, dtype: torch.dtype = torch.float32) -> Tensor:
    """Kinect intrinsics 525/525/319.5/239.5 for 640x480, scaled to ``H x W``.

    Pixel centres are at integer coordinates, so ``cx = W/2 - 0.5`` and ``cy = H/2 - 0.5``.

    Returns:
        ``(3, 3)`` tensor.
    """
    H = check_int(H, "H", 1)
    W = check_int(W, "W", 1)
    fx = 525.0 * W / 640.0
    fy = 525.0 * H / 480.0
    return torch.tensor([[fx, 0.0, W / 2.0 - 0.5], [0.0, fy, H / 2.0 - 0.5], [0.0, 0.0, 1.0]], dtype=dtype)


def _vec(x: Any, name: str, n: int = 3) -> Tensor:
    if isinstance(x, Tensor):
        t = x.detach().to("cpu", _F64).reshape(-1)
    else:
        try:
            t = torch.as_tensor(x, dtype=_F64).reshape(-1)
        except Exception as e:  # noqa: BLE001
            raise TypeError(f"{name} must be a sequence of {n} numbers, got {type(x).__name__}") from e
    if t.numel() != n:
        raise ValueError(f"{name} must have {n} entries, got {t.numel()}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite, got {t.tolist()}")
    return t


def _unit(x: Any, name: str) -> Tensor:
    t = _vec(x, name)
    n = t.norm()
    if n < 1e-12:
        raise ValueError(f"{name} must be a non-zero vector")
    return t / n


def _scalar(x: Any, name: str, positive: bool = True) -> float:
    if isinstance(x, Tensor):
        x = float(x.detach().reshape(-1)[0]) if x.numel() == 1 else x
    if not isinstance(x, (int, float)) or isinstance(x, bool):
        try:
            x = float(x)
        except Exception as e:  # noqa: BLE001
            raise TypeError(f"{name} must be a number, got {type(x).__name__}") from e
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {x}")
    if positive and x <= 0:
        raise ValueError(f"{name} must be > 0, got {x}")
    return x


def _color(c: Any, name: str = "color") -> Tensor | None:
    if c is None:
        return None
    t = _vec(c, name)
    if (t < 0).any() or (t > 1).any():
        raise ValueError(f"{name} must be RGB in [0, 1], got {t.tolist()}")
    return t


def rot_x(a: float) -> Tensor:
    """Rotation about x by ``a`` rad, ``(3,3)`` float64. With y down, a camera ``rot_x(-a)`` (``a > 0``)
    looks down by ``a``."""
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=_F64)


def rot_y(a: float) -> Tensor:
    """Rotation about y (the gravity axis) by ``a`` rad; ``a > 0`` turns +z towards +x (pans right)."""
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=_F64)


def rot_z(a: float) -> Tensor:
    """Rotation about z (optical axis) by ``a`` rad, ``(3,3)`` float64."""
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=_F64)


def look_at(eye: Any, target: Any, up: Any = (0.0, -1.0, 0.0)) -> Tensor:
    """Camera pose ``T_wc (4,4)`` float64 at ``eye`` looking at ``target`` (camera y points down,
    i.e. against ``up``; the world's up is ``-y``)."""
    e, t, u = _vec(eye, "eye"), _vec(target, "target"), _unit(up, "up")
    z = t - e
    if z.norm() < 1e-12:
        raise ValueError("target must differ from eye")
    z = z / z.norm()
    x = torch.linalg.cross(-u, z)  # right = down x forward (x = y x z)
    if x.norm() < 1e-9:
        raise ValueError("viewing direction is parallel to up")
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    T = torch.eye(4, dtype=_F64)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, e
    return T


def _orthonormal_basis(n: Tensor) -> tuple[Tensor, Tensor]:
    a = torch.tensor([1.0, 0, 0], dtype=_F64) if abs(float(n[0])) < 0.9 else torch.tensor([0, 1.0, 0], dtype=_F64)
    u = a - (a @ n) * n
    u = u / u.norm()
    return u, torch.linalg.cross(n, u)


_PALETTE = torch.tensor(
    [[0.80, 0.30, 0.25], [0.25, 0.55, 0.80], [0.35, 0.70, 0.35], [0.85, 0.70, 0.25], [0.60, 0.40, 0.75],
     [0.30, 0.75, 0.75], [0.85, 0.50, 0.20], [0.55, 0.55, 0.55], [0.75, 0.35, 0.55], [0.45, 0.65, 0.20]],
    dtype=_F64,
)


# --------------------------------------------------------------------------- primitives
# Each primitive implements, on world rays o (M,3) / d (M,3) float64:
#   _intersect(o, d) -> (t (M,), face (M,) int64); t = inf where there is no hit
#   _normals(p, face) -> world normals (M,3) (not yet oriented)
#   _distance(p, face) -> distance (M,) of points to the finite surface `face`
#   _surfaces() -> list of (face, SurfaceClass, world params dict, kind)


def _ray_plane(o: Tensor, d: Tensor, n: Tensor, dist: float) -> Tensor:
    den = d @ n
    num = -(o @ n + dist)
    ok = den.abs() > 1e-12
    t = torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), math.inf)
    return torch.where(t > _EPS_T, t, math.inf)


class _Primitive:
    n_faces: int = 1
    color: Tensor | None
    reflectivity: float

    def _init_common(self, color, reflectivity) -> None:
        self.color = _color(color)
        self.reflectivity = _scalar(reflectivity, "reflectivity", positive=False)
        if self.reflectivity < 0:
            raise ValueError(f"reflectivity must be >= 0, got {self.reflectivity}")


@dataclass(eq=False)
class Plane(_Primitive):
    """Infinite plane ``normal . x + d = 0`` (world frame), e.g. floor ``Plane((0,1,0), -h)`` at height
    ``y = h`` below a camera at the origin. ``normal`` is normalised (``d`` scaled with it)."""

    normal: Any
    d: float
    color: Any = None
    reflectivity: float = 1.0

    def __post_init__(self) -> None:
        n = _vec(self.normal, "normal")
        nn = n.norm()
        if nn < 1e-12:
            raise ValueError("normal must be a non-zero vector")
        self.normal = n / nn
        self.d = _scalar(self.d, "d", positive=False) / float(nn)
        self._init_common(self.color, self.reflectivity)

    def _intersect(self, o, d):
        t = _ray_plane(o, d, self.normal.to(o.device), self.d)
        return t, torch.zeros_like(t, dtype=torch.long)

    def _normals(self, p, face):
        return self.normal.to(p.device).expand_as(p)

    def _distance(self, p, face):
        return (p @ self.normal.to(p.device) + self.d).abs()

    def _surfaces(self):
        return [(0, SurfaceClass.PLANE, {"normal": self.normal, "d": self.d}, "plane")]

    def _hull(self):
        return None


@dataclass(eq=False)
class Rect(_Primitive):
    """Finite rectangle (planar patch): ``center (3,)``, ``normal (3,)``, in-plane ``u_axis (3,)``
    (orthogonalised against the normal), ``size_uv = (extent along u, extent along v)`` metres,
    ``v = normal x u``."""

    center: Any
    normal: Any
    u_axis: Any
    size_uv: Any
    reflectivity: float = 1.0
    color: Any = None

    def __post_init__(self) -> None:
        self.center = _vec(self.center, "center")
        self.normal = _unit(self.normal, "normal")
        u = _vec(self.u_axis, "u_axis")
        u = u - (u @ self.normal) * self.normal
        if u.norm() < 1e-9:
            raise ValueError("u_axis must not be parallel to normal")
        self.u_axis = u / u.norm()
        self.v_axis = torch.linalg.cross(self.normal, self.u_axis)
        s = _vec(self.size_uv, "size_uv", 2)
        if (s <= 0).any():
            raise ValueError(f"size_uv must be positive, got {s.tolist()}")
        self.size_uv = s
        self._init_common(self.color, self.reflectivity)

    def _hull(self):
        c, u, v, (su, sv) = self.center, self.u_axis, self.v_axis, self.size_uv.tolist()
        return torch.stack([c + a * u * su / 2 + b * v * sv / 2 for a in (-1, 1) for b in (-1, 1)])

    def _dev(self, dev):
        return (self.center.to(dev), self.normal.to(dev), self.u_axis.to(dev), self.v_axis.to(dev), self.size_uv.to(dev))

    def _intersect(self, o, d):
        c, n, u, v, s = self._dev(o.device)
        t = _ray_plane(o, d, n, float(-(n @ c)))
        fin = torch.isfinite(t)
        p = o + torch.where(fin, t, 0.0)[:, None] * d
        q = p - c
        inside = ((q @ u).abs() <= s[0] / 2) & ((q @ v).abs() <= s[1] / 2)
        t = torch.where(fin & inside, t, math.inf)
        return t, torch.zeros_like(t, dtype=torch.long)

    def _normals(self, p, face):
        return self.normal.to(p.device).expand_as(p)

    def _distance(self, p, face):
        c, n, u, v, s = self._dev(p.device)
        q = p - c
        a = (q @ u).clamp(-s[0] / 2, s[0] / 2)
        b = (q @ v).clamp(-s[1] / 2, s[1] / 2)
        return _vnorm(q - a[:, None] * u - b[:, None] * v, 1)

    def _surfaces(self):
        return [(0, SurfaceClass.PLANE, {"normal": self.normal, "d": float(-(self.normal @ self.center)),
                                          "center": self.center, "u_axis": self.u_axis, "v_axis": self.v_axis,
                                          "size_uv": self.size_uv}, "rect")]


@dataclass(eq=False)
class Box(_Primitive):
    """Box with ``center (3,)``, edge lengths ``size (3,)`` along its local axes, orientation ``R (3,3)``
    (columns = local axes in the world; identity = axis aligned). Six faces, one instance each, in the
    order -x, +x, -y, +y, -z, +z (local)."""

    center: Any
    size: Any
    R: Any = None
    color: Any = None
    reflectivity: float = 1.0
    n_faces: int = field(default=6, init=False)

    def __post_init__(self) -> None:
        self.center = _vec(self.center, "center")
        s = _vec(self.size, "size")
        if (s <= 0).any():
            raise ValueError(f"size must be positive, got {s.tolist()}")
        self.size = s
        if self.R is None:
            self.R = torch.eye(3, dtype=_F64)
        else:
            R = torch.as_tensor(self.R.detach().cpu() if isinstance(self.R, Tensor) else self.R, dtype=_F64)
            if R.shape != (3, 3):
                raise ValueError(f"R must have shape (3,3), got {tuple(R.shape)}")
            if (R.T @ R - torch.eye(3, dtype=_F64)).abs().max() > 1e-6:
                raise ValueError("R must be a rotation matrix (orthonormal)")
            self.R = R
        self._init_common(self.color, self.reflectivity)

    def _intersect(self, o, d):
        R, c, h = self.R.to(o.device), self.center.to(o.device), self.size.to(o.device) / 2
        ol = (o - c) @ R  # local coordinates
        dl = d @ R
        small = dl.abs() < 1e-15
        dls = torch.where(small, 1e-15, dl)
        t1 = (-h - ol) / dls
        t2 = (h - ol) / dls
        tn = torch.minimum(t1, t2)
        tf = torch.maximum(t1, t2)
        # rays parallel to a slab: inside the slab -> unbounded, outside -> miss
        inside_slab = ol.abs() <= h
        tn = torch.where(small, torch.where(inside_slab, -math.inf, math.inf), tn)
        tf = torch.where(small, torch.where(inside_slab, math.inf, -math.inf), tf)
        tmin, axis = tn.max(dim=1)
        tmax = tf.min(dim=1).values
        hit = (tmin <= tmax) & (tmin > _EPS_T) & torch.isfinite(tmin)
        t = torch.where(hit, tmin, math.inf)
        dax = dl.gather(1, axis[:, None])[:, 0]
        face = axis * 2 + (dax < 0).long()  # entering through -side when moving +: face 2a; else 2a+1
        return t, face

    def _face_frame(self, face: Tensor, dev):
        R, c, h = self.R.to(dev), self.center.to(dev), self.size.to(dev) / 2
        axis = face // 2
        sign = (face % 2).to(_F64) * 2 - 1  # face 2a: -a, 2a+1: +a
        n = R.T[axis] * sign[:, None]
        return R, c, h, axis, sign, n

    def _normals(self, p, face):
        return self._face_frame(face, p.device)[5]

    def _distance(self, p, face):
        R, c, h, axis, sign, n = self._face_frame(face, p.device)
        q = (p - c) @ R  # local
        lo, hi = -h.expand_as(q), h.expand_as(q)
        qc = torch.maximum(torch.minimum(q, hi), lo)
        ax_oh = F.one_hot(axis, 3).bool()
        face_coord = (sign[:, None] * h.expand_as(q))
        qc = torch.where(ax_oh, face_coord, qc)
        return _vnorm(q - qc, 1)

    def _hull(self):
        h = self.size / 2
        sg = torch.tensor([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], dtype=_F64)
        return self.center + (sg * h) @ self.R.T

    def faces(self) -> list[Rect]:
        """The six faces as :class:`Rect` (same order as the instance ids)."""
        out = []
        h = self.size / 2
        for f in range(6):
            a, sgn = f // 2, (1.0 if f % 2 else -1.0)
            n = self.R[:, a] * sgn
            b1, b2 = [(a + 1) % 3, (a + 2) % 3]
            out.append(Rect(self.center + n * h[a], n, self.R[:, b1], (float(self.size[b1]), float(self.size[b2])),
                            color=self.color, reflectivity=self.reflectivity))
        return out

    def _surfaces(self):
        return [(f, SurfaceClass.PLANE, r._surfaces()[0][2], "box_face") for f, r in enumerate(self.faces())]


@dataclass(eq=False)
class Cylinder(_Primitive):
    """Cylinder from ``base_center (3,)`` along unit ``axis (3,)`` for ``height`` metres with ``radius``.
    With ``caps=True`` the two end disks are separate plane instances (face 1: base, face 2: top);
    face 0 is the curved side."""

    base_center: Any
    axis: Any
    radius: float
    height: float
    caps: bool = True
    color: Any = None
    reflectivity: float = 1.0

    def __post_init__(self) -> None:
        self.base_center = _vec(self.base_center, "base_center")
        self.axis = _unit(self.axis, "axis")
        self.radius = _scalar(self.radius, "radius")
        self.height = _scalar(self.height, "height")
        self.caps = bool(self.caps)
        self.n_faces = 3 if self.caps else 1
        self._init_common(self.color, self.reflectivity)

    def _intersect(self, o, d):
        b, a = self.base_center.to(o.device), self.axis.to(o.device)
        r, hgt = self.radius, self.height
        w = o - b
        da, wa = d @ a, w @ a
        dp = d - da[:, None] * a
        wp = w - wa[:, None] * a
        A = (dp * dp).sum(1)
        Bq = 2 * (dp * wp).sum(1)
        C = (wp * wp).sum(1) - r * r
        disc = Bq * Bq - 4 * A * C
        ok = (disc >= 0) & (A > 1e-18)
        sq = torch.sqrt(torch.where(ok, disc, torch.ones_like(disc)))  # safe: no NaN gradients at misses
        As = torch.where(ok, A, torch.ones_like(A))
        inf = math.inf
        best = torch.full_like(A, math.inf)
        for sgn in (-1.0, 1.0):
            # numerically stable roots
            tr = (-Bq + sgn * sq) / (2 * As)
            s = wa + tr * da
            good = ok & (tr > _EPS_T) & (s >= 0) & (s <= hgt)
            best = torch.minimum(best, torch.where(good, tr, inf))
        face = torch.zeros_like(best, dtype=torch.long)
        if self.caps:
            for f, off in ((1, 0.0), (2, hgt)):
                c = b + off * a
                tc = _ray_plane(o, d, a, float(-(a @ c)))
                fin = torch.isfinite(tc)
                p = o + torch.where(fin, tc, 0.0)[:, None] * d - c
                rho2 = (p * p).sum(1) - (p @ a) ** 2
                tc = torch.where(fin & (rho2 <= r * r), tc, inf)
                better = tc < best
                best = torch.where(better, tc, best)
                face = torch.where(better, f, face)
        return best, face

    def _hull(self):
        u, v = _orthonormal_basis(self.axis)
        r = self.radius
        return torch.stack([self.base_center + s * self.height * self.axis + a * r * u + b * r * v
                            for s in (0, 1) for a in (-1, 1) for b in (-1, 1)])

    def _normals(self, p, face):
        b, a = self.base_center.to(p.device), self.axis.to(p.device)
        q = p - b
        radial = q - (q @ a)[:, None] * a
        r2 = (radial * radial).sum(1, keepdim=True)
        rn = torch.sqrt(torch.where(r2 > 1e-300, r2, torch.ones_like(r2)))
        side = radial / rn
        axn = a.expand_as(p)
        return torch.where((face == 0)[:, None], side, axn)

    def _distance(self, p, face):
        b, a = self.base_center.to(p.device), self.axis.to(p.device)
        r, hgt = self.radius, self.height
        q = p - b
        s = q @ a
        rho = _vnorm(q - s[:, None] * a, 1)
        # side: radial offset and overshoot beyond the height range
        ds = torch.sqrt((rho - r) ** 2 + (torch.clamp(-s, min=0) + torch.clamp(s - hgt, min=0)) ** 2)
        # caps: disk at s=0 (face 1) or s=h (face 2)
        s0 = torch.where(face == 2, torch.full_like(s, hgt), 0.0)
        dc = torch.sqrt((s - s0) ** 2 + torch.clamp(rho - r, min=0) ** 2)
        return torch.where(face == 0, ds, dc)

    def _surfaces(self):
        out = [(0, SurfaceClass.CYLINDER, {"axis": self.axis, "origin": self.base_center, "radius": self.radius,
                                            "height": (0.0, self.height)}, "cylinder")]
        if self.caps:
            for f, off in ((1, 0.0), (2, self.height)):
                c = self.base_center + off * self.axis
                out.append((f, SurfaceClass.PLANE, {"normal": self.axis, "d": float(-(self.axis @ c)), "center": c,
                                                     "radius": self.radius}, "cap"))
        return out


@dataclass(eq=False)
class Sphere(_Primitive):
    """Sphere with ``center (3,)`` and ``radius`` metres."""

    center: Any
    radius: float
    color: Any = None
    reflectivity: float = 1.0

    def __post_init__(self) -> None:
        self.center = _vec(self.center, "center")
        self.radius = _scalar(self.radius, "radius")
        self._init_common(self.color, self.reflectivity)

    def _intersect(self, o, d):
        c = self.center.to(o.device)
        w = o - c
        A = (d * d).sum(1)
        Bq = 2 * (d * w).sum(1)
        C = (w * w).sum(1) - self.radius ** 2
        disc = Bq * Bq - 4 * A * C
        ok = disc >= 0
        sq = torch.sqrt(torch.where(ok, disc, torch.ones_like(disc)))  # safe: no NaN gradients at misses
        inf = math.inf
        t1 = (-Bq - sq) / (2 * A)
        t2 = (-Bq + sq) / (2 * A)
        t = torch.where(ok & (t1 > _EPS_T), t1, torch.where(ok & (t2 > _EPS_T), t2, inf))
        return t, torch.zeros_like(t, dtype=torch.long)

    def _hull(self):
        r = self.radius
        return self.center + r * torch.tensor([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], dtype=_F64)

    def _normals(self, p, face):
        q = p - self.center.to(p.device)
        return q / _vnorm(q, 1, True).clamp_min(1e-300)

    def _distance(self, p, face):
        return (_vnorm(p - self.center.to(p.device), 1) - self.radius).abs()

    def _surfaces(self):
        return [(0, SurfaceClass.SPHERE, {"center": self.center, "radius": self.radius}, "sphere")]


_PRIMS = (Plane, Rect, Box, Cylinder, Sphere)


# --------------------------------------------------------------------------- scene
@dataclass(eq=False)
class Scene:
    """A list of primitives (world frame) plus a default camera.

    Args:
        primitives: list of :class:`Plane`, :class:`Rect`, :class:`Box`, :class:`Cylinder`, :class:`Sphere`.
        K: default ``(3,3)`` intrinsics (``None``: :func:`default_K` for ``H x W``).
        H, W: default image size.
        T_wc: default camera pose ``(4,4)`` (``None``: identity).
        name: free text.

    Instance ids are assigned in primitive order: each primitive takes ``n_faces`` consecutive ids
    (planes/rects/spheres 1, boxes 6, cylinders 3 with caps else 1); ``Scene.instance_table`` lists them.
    """

    primitives: list
    K: Any = None
    H: int = 480
    W: int = 640
    T_wc: Any = None
    name: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.primitives, (list, tuple)):
            raise TypeError(f"primitives must be a list, got {type(self.primitives).__name__}")
        self.primitives = list(self.primitives)
        for i, p in enumerate(self.primitives):
            if not isinstance(p, _PRIMS):
                raise TypeError(f"primitives[{i}] must be a Plane/Rect/Box/Cylinder/Sphere, got {type(p).__name__}")
        self.H = check_int(self.H, "H", 1)
        self.W = check_int(self.W, "W", 1)
        if self.K is not None:
            K = torch.as_tensor(self.K.detach().cpu() if isinstance(self.K, Tensor) else self.K, dtype=_F64)
            if K.shape != (3, 3):
                raise ValueError(f"K must have shape (3,3), got {tuple(K.shape)}")
            self.K = K
        if self.T_wc is not None:
            T = torch.as_tensor(self.T_wc.detach().cpu() if isinstance(self.T_wc, Tensor) else self.T_wc, dtype=_F64)
            if T.shape != (4, 4):
                raise ValueError(f"T_wc must have shape (4,4), got {tuple(T.shape)}")
            self.T_wc = T
        else:
            self.T_wc = torch.eye(4, dtype=_F64)
        # instance table
        self.instance_table: list[dict] = []
        self._first_id: list[int] = []
        nid = 0
        for g, p in enumerate(self.primitives):
            self._first_id.append(nid)
            for face, cls, params, kind in p._surfaces():
                col = p.color if p.color is not None else _PALETTE[(nid * 7 + g) % len(_PALETTE)]
                self.instance_table.append({"id": nid + face, "group": g, "face": face, "cls": cls, "params": params,
                                            "kind": kind, "color": col, "reflectivity": p.reflectivity})
            nid += p.n_faces
        self.n_instances = nid

    def default_K(self) -> Tensor:
        return self.K if self.K is not None else default_K(self.H, self.W, _F64)


# --------------------------------------------------------------------------- result
@dataclass
class Rendered:
    """Result of :func:`render` for ``B`` views.

    Attributes:
        depth: ``(B,1,H,W)`` metres (z along the optical axis), ``0`` = no hit.
        valid: ``(B,1,H,W)`` bool.
        instance: ``(B,H,W)`` int64 instance id (``-1`` none).
        group: ``(B,H,W)`` int64 primitive index (``-1`` none).
        surface_class: ``(B,H,W)`` int64 :class:`SurfaceClass` value (``-1`` none); EDGE / CORNER near creases.
        normals: ``(B,3,H,W)`` exact unit normals, camera frame, towards the camera (``0`` where no hit).
        points: ``(B,3,H,W)`` camera-frame points (``0`` where no hit).
        K: ``(B,3,3)``; T_wc: ``(B,4,4)`` float64.
        instances: per frame a dict ``{id: {"cls", "params", "group", "kind", "n_pixels"}}`` of the visible
            instances with exact parameters in that frame's camera frame.
        color: ``(B,3,H,W)`` RGB in ``[0,1]`` (``0`` background).
        reflectivity: ``(B,1,H,W)`` (``0`` background).
        amplitude: optional ``(B,1,H,W)`` (set by sensor models).
        timestamps: optional ``(B,)`` float64 seconds.
    """

    depth: Tensor
    valid: Tensor
    instance: Tensor
    group: Tensor
    surface_class: Tensor
    normals: Tensor
    points: Tensor
    K: Tensor
    T_wc: Tensor
    instances: list
    color: Tensor | None = None
    reflectivity: Tensor | None = None
    amplitude: Tensor | None = None
    timestamps: Tensor | None = None

    @property
    def B(self) -> int:
        return self.depth.shape[0]

    def frames(self, depth: Tensor | None = None, amplitude: Tensor | None = None, color: bool = True):
        """As :class:`env3d_torch.Frames` (``depth`` overrides the exact depth, e.g. a noisy one)."""
        from ..frames import Frames

        amp = amplitude if amplitude is not None else self.amplitude
        return Frames.from_depth(self.depth if depth is None else depth, self.K.to(self.depth.dtype),
                                 color=self.color if color else None, amplitude=amp, timestamps=self.timestamps)

    def to(self, device) -> "Rendered":
        """All tensors on ``device`` (the per-frame ``instances`` parameters stay on the CPU)."""
        mv = lambda x: None if x is None else x.to(device)  # noqa: E731
        return Rendered(mv(self.depth), mv(self.valid), mv(self.instance), mv(self.group), mv(self.surface_class),
                        mv(self.normals), mv(self.points), mv(self.K), mv(self.T_wc), self.instances, mv(self.color),
                        mv(self.reflectivity), mv(self.amplitude), mv(self.timestamps))

    def __getitem__(self, idx) -> "Rendered":
        """Frames ``idx`` (int or slice) as a new :class:`Rendered`."""
        if isinstance(idx, int):
            idx = slice(idx, idx + 1 if idx != -1 else None)
        sl = lambda x: None if x is None else x[idx]  # noqa: E731
        return Rendered(self.depth[idx], self.valid[idx], self.instance[idx], self.group[idx], self.surface_class[idx],
                        self.normals[idx], self.points[idx], self.K[idx], self.T_wc[idx], self.instances[idx],
                        sl(self.color), sl(self.reflectivity), sl(self.amplitude), sl(self.timestamps))


# --------------------------------------------------------------------------- renderer
def _batch_pose(T_wc, B_hint: int | None, name="T_wc") -> Tensor:
    if isinstance(T_wc, Tensor):
        T = T_wc.to(_F64) if T_wc.requires_grad else T_wc.detach().to(_F64)
    else:
        try:
            T = torch.as_tensor(T_wc, dtype=_F64)
        except Exception as e:  # noqa: BLE001
            raise TypeError(f"{name} must be a (4,4) or (B,4,4) tensor, got {type(T_wc).__name__}") from e
    if T.dim() == 2:
        T = T[None]
    if T.dim() != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"{name} must have shape (4,4) or (B,4,4), got {tuple(T.shape)}")
    if not torch.isfinite(T.detach()).all():
        raise ValueError(f"{name} must be finite")
    R = T.detach()[:, :3, :3]
    if (R.transpose(1, 2) @ R - torch.eye(3, dtype=_F64, device=T.device)).abs().max() > 1e-5:
        raise ValueError(f"{name} rotation part must be orthonormal")
    return T


def _transform_params(params: dict, R: Tensor, t: Tensor, cls: SurfaceClass, dtype) -> dict:
    """World params -> camera params (R, t: world->camera, p_c = R p_w + t)."""
    out = {}
    if cls == SurfaceClass.PLANE:
        n = R @ params["normal"]
        c0 = -params["d"] * params["normal"]  # a point of the plane
        dd = float(-(n @ (R @ c0 + t)))
        if dd < 0:  # orient towards the camera (n . p < 0 <=> d > 0)
            n, dd = -n, -dd
        out["normal"] = n.to(dtype)
        out["d"] = dd
        for k in ("center",):
            if k in params:
                out[k] = (R @ params[k] + t).to(dtype)
        for k in ("u_axis", "v_axis"):
            if k in params:
                out[k] = (R @ params[k]).to(dtype)
        if "size_uv" in params:
            out["size_uv"] = params["size_uv"].to(dtype)
        if "radius" in params:
            out["radius"] = float(params["radius"])
    elif cls == SurfaceClass.CYLINDER:
        out["axis"] = (R @ params["axis"]).to(dtype)
        out["origin"] = (R @ params["origin"] + t).to(dtype)
        out["radius"] = float(params["radius"])
        out["height"] = tuple(float(h) for h in params["height"])
    else:
        out["center"] = (R @ params["center"] + t).to(dtype)
        out["radius"] = float(params["radius"])
    return out


def render(
    scene: Scene,
    T_wc: Any = None,
    K: Any = None,
    H: int | None = None,
    W: int | None = None,
    band_px: int = 3,
    crease_tol_px: float = 2.5,
    shade: bool = True,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
    num_threads: int | None = 1,
) -> Rendered:
    """Ray-cast ``scene`` from ``B`` camera poses (exact depth, labels, normals).

    Args:
        scene: the :class:`Scene`.
        T_wc: ``(4,4)`` or ``(B,4,4)`` camera-to-world poses (default: ``scene.T_wc``).
        K: ``(3,3)`` or ``(B,3,3)`` intrinsics (default: ``scene.K`` or :func:`default_K`).
        H, W: image size (default: the scene's).
        band_px: pixels within ``band_px`` of a crease (two surfaces meeting in 3-D) are EDGE; where
            ``>= 3`` surfaces' creases meet, CORNER. ``0`` disables.
        crease_tol_px: two surfaces adjacent in the image meet in 3-D if a boundary point lies within
            ``crease_tol_px`` pixel footprints (``z / f``) of the other finite surface.
        shade: Lambert-like shading of the colour (``0.35 + 0.65 |cos incidence|``).
        dtype: float dtype of the outputs (computation is float64).
        device: output device (default: that of ``T_wc``/``K`` if tensors, else CPU).
        num_threads: torch CPU threads while rendering (restored afterwards); ``None`` leaves the
            setting alone. The ray caster runs a few hundred medium-sized ops; on a shared CPU one
            thread was 5-25x faster than two (see ``docs/results_synthetic.md``).

    Returns:
        :class:`Rendered`.
    """
    if num_threads is None:
        return _render(scene, T_wc, K, H, W, band_px, crease_tol_px, shade, dtype, device)
    num_threads = check_int(num_threads, "num_threads", 1)
    old = torch.get_num_threads()
    if old == num_threads:
        return _render(scene, T_wc, K, H, W, band_px, crease_tol_px, shade, dtype, device)
    torch.set_num_threads(num_threads)
    try:
        return _render(scene, T_wc, K, H, W, band_px, crease_tol_px, shade, dtype, device)
    finally:
        torch.set_num_threads(old)


def _render(scene, T_wc, K, H, W, band_px, crease_tol_px, shade, dtype, device) -> Rendered:
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a Scene, got {type(scene).__name__}")
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise TypeError(f"dtype must be a floating point torch.dtype, got {dtype}")
    band_px = check_int(band_px, "band_px", 0)
    check_positive(crease_tol_px, "crease_tol_px")
    H = scene.H if H is None else check_int(H, "H", 1)
    W = scene.W if W is None else check_int(W, "W", 1)
    if device is None:
        device = T_wc.device if isinstance(T_wc, Tensor) else (K.device if isinstance(K, Tensor) else torch.device("cpu"))
    device = torch.device(device)
    T = _batch_pose(scene.T_wc if T_wc is None else T_wc, None).to(device)
    B = T.shape[0]
    if K is None:
        if scene.K is None:
            Kt = default_K(H, W, _F64)
        else:
            Kt = scene.K.clone()
            if (H, W) != (scene.H, scene.W):  # scale the scene's intrinsics to the requested size
                sx, sy = W / scene.W, H / scene.H
                Kt[0, 0] *= sx; Kt[1, 1] *= sy
                Kt[0, 2] = (Kt[0, 2] + 0.5) * sx - 0.5; Kt[1, 2] = (Kt[1, 2] + 0.5) * sy - 0.5
    else:
        Kt = K
    if isinstance(Kt, Tensor):
        Kt = Kt.to(_F64) if Kt.requires_grad else Kt.detach().to(_F64)
    else:
        try:
            Kt = torch.as_tensor(Kt, dtype=_F64)
        except Exception as e:  # noqa: BLE001
            raise TypeError(f"K must be a (3,3) or (B,3,3) tensor, got {type(K).__name__}") from e
    Kt = Kt.to(device)
    if Kt.dim() == 2:
        Kt = Kt[None]
    if Kt.dim() != 3 or Kt.shape[1:] != (3, 3):
        raise ValueError(f"K must have shape (3,3) or (B,3,3), got {tuple(Kt.shape)}")
    if Kt.shape[0] == 1 and B > 1:
        Kt = Kt.expand(B, 3, 3)
    if T.shape[0] == 1 and Kt.shape[0] > 1:
        T = T.expand(Kt.shape[0], 4, 4)
        B = Kt.shape[0]
    if Kt.shape[0] != B:
        raise ValueError(f"K has batch size {Kt.shape[0]} but T_wc has {B}")
    if not torch.isfinite(Kt).all() or (Kt[:, 0, 0] <= 0).any() or (Kt[:, 1, 1] <= 0).any():
        raise ValueError("K must be finite with positive focal lengths")
    Kt = Kt.contiguous()
    T = T.contiguous()
    chunk = max(1, _CHUNK_PIXELS // (H * W))
    if B > chunk:  # large batches: render in chunks (the temporaries of a whole batch thrash the cache)
        parts = [_render(scene, T[s: s + chunk], Kt[s: s + chunk], H, W, band_px, crease_tol_px, shade, dtype, device)
                 for s in range(0, B, chunk)]
        return _cat_rendered(parts)

    N = H * W
    rays_c = pixel_rays(Kt, H, W).reshape(B, 3, N)  # float64, z = 1
    Rwc = T[:, :3, :3]
    d = (Rwc @ rays_c).transpose(1, 2).reshape(B * N, 3)
    o_b = T[:, :3, 3]  # (B, 3) ray origins (one per frame, broadcast over its rays)

    M = B * N
    best_t = torch.full((B, H, W), math.inf, dtype=_F64, device=device)
    best_g = torch.full((B, H, W), -1, dtype=torch.long, device=device)
    best_f = torch.zeros((B, H, W), dtype=torch.long, device=device)
    d4 = d.reshape(B, H, W, 3)
    windows = _screen_windows(scene, T, Kt, H, W)
    for g, prim in enumerate(scene.primitives):
        for b, win in enumerate(windows[g]):
            if win is None:
                continue
            y0, y1, x0, x1 = win
            sub = (b, slice(y0, y1), slice(x0, x1))
            oo, dd = o_b[b: b + 1], d4[sub].reshape(-1, 3)
            t, face = prim._intersect(oo, dd)
            shp = (y1 - y0, x1 - x0)
            t, face = t.reshape(shp), face.reshape(shp)
            bt = best_t[sub]
            better = t < bt
            best_t[sub] = torch.where(better, t, bt)
            best_g[sub] = torch.where(better, g, best_g[sub])
            best_f[sub] = torch.where(better, face, best_f[sub])
    best_t, best_g, best_f = best_t.reshape(M), best_g.reshape(M), best_f.reshape(M)

    hit = torch.isfinite(best_t)
    tz = torch.where(hit, best_t, 0.0)
    pw = (o_b[:, None, :] + tz.view(B, N, 1) * d.view(B, N, 3)).reshape(M, 3)
    nw = torch.zeros_like(pw)
    inst = torch.full((M,), -1, dtype=torch.long, device=device)
    first = torch.tensor(scene._first_id + [scene.n_instances], dtype=torch.long, device=device)
    for g, prim in enumerate(scene.primitives):
        idx = (best_g == g).nonzero(as_tuple=True)[0]
        if idx.numel() == 0:
            continue
        nw[idx] = prim._normals(pw[idx], best_f[idx])
    inst = torch.where(hit, first[best_g.clamp_min(0)] + best_f, inst)

    # camera frame: points = t * ray (exact), normals rotated and oriented towards the camera
    depth64 = tz.reshape(B, 1, H, W)
    pts64 = depth64 * rays_c.reshape(B, 3, H, W)
    nc = (Rwc.transpose(1, 2) @ nw.reshape(B, N, 3).transpose(1, 2)).reshape(B, 3, H, W)
    flip = (nc * pts64).sum(1, keepdim=True) > 0
    nc = torch.where(flip, -nc, nc)
    nn2 = (nc * nc).sum(1, keepdim=True)
    nc = nc / torch.sqrt(torch.where(nn2 > 1e-300, nn2, torch.ones_like(nn2)))
    valid = hit.reshape(B, 1, H, W)
    nc = torch.where(valid, nc, 0.0)

    inst_img = inst.reshape(B, H, W)
    group_img = torch.where(hit, best_g, -1).reshape(B, H, W)

    # per-instance lookup tables
    tab = scene.instance_table
    n_inst = max(scene.n_instances, 1)
    base_cls = torch.full((n_inst,), -1, dtype=torch.long, device=device)
    colors = torch.zeros((n_inst, 3), dtype=_F64, device=device)
    refl = torch.zeros((n_inst,), dtype=_F64, device=device)
    for e in tab:
        base_cls[e["id"]] = int(e["cls"])
        colors[e["id"]] = e["color"].to(device)
        refl[e["id"]] = e["reflectivity"]
    safe = inst_img.clamp_min(0)
    cls_img = torch.where(inst_img >= 0, base_cls[safe], -1)

    # ---- creases (EDGE / CORNER)
    if band_px > 0 and scene.n_instances > 1:
        with torch.no_grad():
            cls_img = _crease_labels(scene, inst_img, group_img, best_f.reshape(B, H, W), pw.reshape(B, H, W, 3),
                                 depth64[:, 0], Kt, cls_img, band_px, crease_tol_px)

    # colour and reflectivity
    pp2 = (pts64 * pts64).sum(1, keepdim=True)
    cosi = (-(nc * pts64).sum(1, keepdim=True) / torch.sqrt(torch.where(pp2 > 1e-300, pp2, torch.ones_like(pp2)))).abs()
    col = colors[safe].permute(0, 3, 1, 2)
    if shade:
        col = col * (0.35 + 0.65 * cosi)
    col = torch.where(valid, col, 0.0).clamp(0, 1)
    refl_img = torch.where(valid, refl[safe][:, None], 0.0)

    # per-frame instance dicts (camera frame)
    counts = torch.zeros((B, n_inst), dtype=torch.long, device=device)
    counts.scatter_add_(1, safe.reshape(B, -1), (inst_img >= 0).reshape(B, -1).long())
    counts = counts.cpu()
    Tcw = torch.linalg.inv(T.detach()).cpu()
    instances = []
    for b in range(B):
        R, t = Tcw[b, :3, :3], Tcw[b, :3, 3]
        fr = {}
        for e in tab:
            c = int(counts[b, e["id"]])
            if c == 0:
                continue
            fr[e["id"]] = {"cls": e["cls"], "params": _transform_params(e["params"], R, t, e["cls"], _F64),
                           "group": e["group"], "kind": e["kind"], "n_pixels": c}
        instances.append(fr)

    return Rendered(
        depth=depth64.to(dtype), valid=valid, instance=inst_img, group=group_img, surface_class=cls_img,
        normals=nc.to(dtype), points=pts64.to(dtype), K=Kt.clone(), T_wc=T.clone(), instances=instances,
        color=col.to(dtype), reflectivity=refl_img.to(dtype),
    )


render_scene = render


def _cat_rendered(parts: list) -> Rendered:
    cat = lambda name: None if getattr(parts[0], name) is None else torch.cat([getattr(p, name) for p in parts])  # noqa: E731
    inst = []
    for p in parts:
        inst += p.instances
    return Rendered(depth=cat("depth"), valid=cat("valid"), instance=cat("instance"), group=cat("group"),
                    surface_class=cat("surface_class"), normals=cat("normals"), points=cat("points"), K=cat("K"),
                    T_wc=cat("T_wc"), instances=inst, color=cat("color"), reflectivity=cat("reflectivity"),
                    amplitude=cat("amplitude"), timestamps=cat("timestamps"))


def _screen_windows(scene: Scene, T: Tensor, K: Tensor, H: int, W: int) -> list:
    """Per primitive and frame the pixel window ``(y0, y1, x0, x1)`` that can see it (``None``: off
    screen). Conservative: the bounding box of the projected corners of a convex hull of the
    primitive (box corners, a rectangle's corners, the box around a cylinder or sphere), padded by
    2 pixels; infinite planes and hulls reaching behind the camera get the whole image."""
    B = T.shape[0]
    Tcw = torch.linalg.inv(T.detach())
    full = (0, H, 0, W)
    out = []
    Kc = K.cpu()
    fx, fy, cx, cy = Kc[:, 0, 0, None], Kc[:, 1, 1, None], Kc[:, 0, 2, None], Kc[:, 1, 2, None]
    Rcw, tcw = Tcw[:, :3, :3].cpu(), Tcw[:, :3, 3].cpu()
    for prim in scene.primitives:
        hull = prim._hull()
        if hull is None:
            out.append([full] * B)
            continue
        pc = hull[None] @ Rcw.transpose(1, 2) + tcw[:, None]  # (B, n, 3)
        z = pc[..., 2]
        front = z > 1e-3
        zs = torch.where(front, z, torch.ones_like(z))
        u = fx * pc[..., 0] / zs + cx
        v = fy * pc[..., 1] / zs + cy
        umin, umax = u.min(1).values.tolist(), u.max(1).values.tolist()
        vmin, vmax = v.min(1).values.tolist(), v.max(1).values.tolist()
        all_front, none_front = front.all(1).tolist(), (z <= _EPS_T).all(1).tolist()
        wins = []
        for b in range(B):
            if none_front[b]:
                wins.append(None)
            elif not all_front[b]:
                wins.append(full)
            else:
                x0, x1 = max(0, math.floor(umin[b]) - 2), min(W, math.ceil(umax[b]) + 3)
                y0, y1 = max(0, math.floor(vmin[b]) - 2), min(H, math.ceil(vmax[b]) + 3)
                wins.append((y0, y1, x0, x1) if (x0 < x1 and y0 < y1) else None)
        out.append(wins)
    return out


def _crease_labels(scene, inst, group, face, pw, z, K, cls_img, band_px, tol_px):
    """EDGE within ``band_px`` of image boundaries between instances that meet in 3-D; CORNER where the
    crease bands of >= 3 instances overlap."""
    B, H, W = inst.shape
    dev = inst.device
    f = torch.minimum(K[:, 0, 0], K[:, 1, 1]).view(B, 1, 1)
    pairs = []
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        x0, x1 = max(0, -dx), W - max(0, dx)
        a = inst[:, 0: H - dy, x0:x1]
        bq = inst[:, dy:H, x0 + dx: x1 + dx]
        m = (a >= 0) & (bq >= 0) & (a != bq)
        bi, yi, xi = m.nonzero(as_tuple=True)
        pairs.append((bi, yi, xi + x0, yi + dy, xi + x0 + dx))
    if not pairs:
        return cls_img
    bi = torch.cat([p[0] for p in pairs])
    if bi.numel() == 0:
        return cls_img
    ya = torch.cat([p[1] for p in pairs]); xa = torch.cat([p[2] for p in pairs])
    yb = torch.cat([p[3] for p in pairs]); xb = torch.cat([p[4] for p in pairs])
    P = pw[bi, ya, xa]
    Q = pw[bi, yb, xb]
    ia, ib = inst[bi, ya, xa], inst[bi, yb, xb]
    ga, gb = group[bi, ya, xa], group[bi, yb, xb]
    fa, fb = face[bi, ya, xa], face[bi, yb, xb]
    zmax = torch.maximum(z[bi, ya, xa], z[bi, yb, xb])
    tol = tol_px * zmax / f[bi, 0, 0]
    dQ = torch.full_like(zmax, math.inf)  # distance of Q (on b) to surface a
    dP = torch.full_like(zmax, math.inf)  # distance of P (on a) to surface b
    for g, prim in enumerate(scene.primitives):
        s = (ga == g).nonzero(as_tuple=True)[0]
        if s.numel():
            dQ[s] = prim._distance(Q[s], fa[s])
        s = (gb == g).nonzero(as_tuple=True)[0]
        if s.numel():
            dP[s] = prim._distance(P[s], fb[s])
    crease = torch.minimum(dQ, dP) <= tol
    bi, ya, xa, yb, xb, ia, ib = (x[crease] for x in (bi, ya, xa, yb, xb, ia, ib))
    if bi.numel() == 0:
        return cls_img
    k = 2 * (band_px - 1) + 1
    # one band per crease pair (i, j): its seed pixels on both sides, dilated
    rad = k // 2
    lo, hi = torch.minimum(ia, ib), torch.maximum(ia, ib)
    n_id = int(hi.max()) + 1
    pair_key = lo * n_id + hi
    keys = torch.unique(pair_key)
    any_seed = torch.zeros((B, H, W), dtype=torch.bool, device=dev)
    deg: dict[int, Tensor] = {}  # instance -> (B,H,W) number of its crease pairs covering a pixel
    for key in keys.tolist():
        sel = pair_key == key
        bs = torch.cat([bi[sel], bi[sel]])
        ys = torch.cat([ya[sel], yb[sel]])
        xs = torch.cat([xa[sel], xb[sel]])
        y0, y1 = max(0, int(ys.min()) - rad), min(H, int(ys.max()) + rad + 1)
        x0, x1 = max(0, int(xs.min()) - rad), min(W, int(xs.max()) + rad + 1)
        m = torch.zeros((B, y1 - y0, x1 - x0), dtype=torch.float32, device=dev)
        m[bs, ys - y0, xs - x0] = 1
        if k > 1:
            m = F.max_pool2d(m[:, None], k, stride=1, padding=rad)[:, 0]
        mb = m > 0
        any_seed[:, y0:y1, x0:x1] |= mb
        for i in (key // n_id, key % n_id):
            if i not in deg:
                deg[i] = torch.zeros((B, H, W), dtype=torch.uint8, device=dev)
            deg[i][:, y0:y1, x0:x1] += mb.to(torch.uint8)
    # CORNER: >= 3 instances each in >= 2 crease pairs here (three surfaces meeting pairwise, e.g. a
    # box corner), not just two parallel creases close together (a thin face between two others)
    count = torch.zeros((B, H, W), dtype=torch.int32, device=dev)
    for dm in deg.values():
        count += (dm >= 2).int()
    valid = inst >= 0
    out = torch.where(any_seed & valid, int(SurfaceClass.EDGE), cls_img)
    out = torch.where((count >= 3) & valid, int(SurfaceClass.CORNER), out)
    return out
