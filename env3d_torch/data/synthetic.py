"""Synthetic labelled scenes: analytic primitives, an exact batched ray caster, sensor models,
camera trajectories and preset indoor scenes (the project's main test and demo data).

World frame: x right, y DOWN (gravity +y), z forward; presets put the floor at ``y = 0`` and the
camera above it (``y < 0``). See ``docs/synthetic.md``.

Example::

    from env3d_torch.data.synthetic import make_preset, render, structured_light_noise
    scene = make_preset("table", "near", seed=0)
    r = render(scene, H=240, W=320)
    noisy = structured_light_noise(r.depth, torch.Generator().manual_seed(0), normals=r.normals, points=r.points)
    frames = r.frames(depth=noisy)
"""
from __future__ import annotations

import math
import torch
from torch import Tensor

from .._checks import check_int
from .scene import (  # noqa: F401
    _F64, Box, Cylinder, Plane, Rect, Rendered, Scene, Sphere, default_K, look_at, render, render_scene, rot_x, rot_y,
    rot_z,
)
from .sensors import structured_light_noise, tof_sensor, KINECT_SIGMA_COEF  # noqa: F401
from .trajectories import trajectory, so3_exp, TRAJECTORY_KINDS  # noqa: F401

__all__ = [
    "Rect", "Plane", "Box", "Cylinder", "Sphere", "Scene", "Rendered", "render", "render_scene", "make_preset",
    "PRESETS", "VIEWS", "structured_light_noise", "tof_sensor", "trajectory", "render_sequence", "default_K",
    "look_at", "rot_x", "rot_y", "rot_z", "camera_pose", "gt_segments", "gt_regions", "so3_exp", "TRAJECTORY_KINDS", "KINECT_SIGMA_COEF",
]

PRESETS = ("kitchen", "table", "office", "cupboard")
VIEWS = {"near": 1.8, "far": 3.0}  # max depth (m) of every surface in the default view

# camera height above the floor (m), downward tilt (rad), distance to the back wall (m).
# Max depth in the default view = sin(tilt) * h + cos(tilt) * wall (the floor/wall junction).
_VIEW_CAM = {"near": (1.2, math.radians(30.0), 1.25), "far": (1.3, math.radians(15.0), 2.6)}

_WALL = (0.86, 0.85, 0.80)
_FLOOR = (0.55, 0.45, 0.35)
_WOOD = (0.70, 0.52, 0.32)
_WHITE = (0.92, 0.92, 0.90)


def camera_pose(height: float, tilt: float, x: float = 0.0, z: float = 0.0, pan: float = 0.0) -> Tensor:
    """``T_wc (4,4)`` float64 of a camera ``height`` m above the floor (``y = -height``) at ``(x, z)``,
    panned by ``pan`` rad about the gravity axis and looking down by ``tilt`` rad."""
    T = torch.eye(4, dtype=_F64)
    T[:3, :3] = rot_y(pan) @ rot_x(-tilt)
    T[:3, 3] = torch.tensor([x, -height, z], dtype=_F64)
    return T


class _Rng:
    def __init__(self, seed: int):
        self.g = torch.Generator().manual_seed(int(seed))

    def u(self, lo: float, hi: float) -> float:
        return float(lo + (hi - lo) * torch.rand((), generator=self.g, dtype=_F64))

    def i(self, lo: int, hi: int) -> int:  # inclusive
        return int(torch.randint(lo, hi + 1, (), generator=self.g))

    def color(self) -> tuple:
        return tuple(float(c) for c in 0.25 + 0.7 * torch.rand(3, generator=self.g, dtype=_F64))


def _place(rng: _Rng, n: int, x_rng, z_rng, radii, min_gap=0.02, tries=200):
    """Non-overlapping discs (x, z, r) in a rectangle (rejection sampling; a loop over objects)."""
    out = []
    for _ in range(n):
        for _t in range(tries):
            r = rng.u(*radii)
            x = rng.u(x_rng[0] + r, x_rng[1] - r)
            z = rng.u(z_rng[0] + r, z_rng[1] - r)
            if all(math.hypot(x - a, z - b) > r + c + min_gap for a, b, c in out):
                out.append((x, z, r))
                break
    return out


def _room(zw: float, side_x: float | None = None) -> list:
    prims = [Plane((0, 1, 0), 0.0, color=_FLOOR), Plane((0, 0, 1), -zw, color=_WALL)]
    if side_x is not None:
        prims.append(Plane((1, 0, 0), -side_x, color=_WALL))
    return prims


def _table(cx: float, cz: float, sx: float, sz: float, top_y: float, thick=0.04, leg=0.05, color=_WOOD) -> list:
    """Table top (box) on four legs; ``top_y`` is the (negative) height of the top surface."""
    h = -top_y
    out = [Box((cx, top_y + thick / 2, cz), (sx, thick, sz), color=color)]
    leg_h = h - thick
    for ex in (-1, 1):
        for ez in (-1, 1):
            out.append(Box((cx + ex * (sx / 2 - leg), -leg_h / 2, cz + ez * (sz / 2 - leg)), (leg, leg_h, leg), color=color))
    return out


def _can(x, z, r, hgt, y0, color) -> Cylinder:
    return Cylinder((x, y0, z), (0, -1, 0), r, hgt, caps=True, color=color)


def make_preset(name: str, view: str = "near", seed: int = 0, H: int = 480, W: int = 640) -> Scene:
    """A labelled indoor scene like the source's 8 labelled scenes (4 scenes x near/far).

    Args:
        name: ``"kitchen"`` (counter with cupboard doors, walls incl. a side wall, floor, cans),
            ``"table"`` (table with cans and bowls: cylinders of radius 3-8 cm, a ball),
            ``"office"`` (desk, boxes, monitor, a bin cylinder), ``"cupboard"`` (shelf unit with items).
        view: ``"near"`` (every surface <= 1.8 m deep in the default view) or ``"far"`` (<= 3.0 m).
        seed: object placement / sizes / colours.
        H, W: default image size of the scene.

    Returns:
        :class:`Scene` whose ``T_wc`` is the default view (floor at ``y = 0``, back wall ahead).
    """
    if not isinstance(name, str) or name not in PRESETS:
        raise ValueError(f"name must be one of {PRESETS}, got {name!r}")
    if not isinstance(view, str) or view not in VIEWS:
        raise ValueError(f"view must be one of {tuple(VIEWS)}, got {view!r}")
    seed = check_int(seed, "seed", 0)
    h, tilt, zw = _VIEW_CAM[view]
    rng = _Rng(seed * 7919 + PRESETS.index(name) * 104729)
    prims: list = []
    if name == "table":
        prims += _room(zw)
        top_y = -rng.u(0.72, 0.78)
        tz = zw - 0.15 - 0.35
        sx = rng.u(1.0, 1.3)
        prims += _table(0.0, tz, sx, 0.7, top_y)
        objs = _place(rng, rng.i(4, 6), (-sx / 2 + 0.05, sx / 2 - 0.05), (tz - 0.3, tz + 0.3), (0.03, 0.08), min_gap=0.03)
        for k, (x, z, r) in enumerate(objs):
            if k == 0:  # a ball (sphere) on the table
                rr = min(r, 0.05)
                prims.append(Sphere((x, top_y - rr, z), rr, color=rng.color()))
            elif r > 0.06:  # bowl: wide and low
                prims.append(_can(x, z, r, rng.u(0.04, 0.07), top_y, rng.color()))
            else:  # can
                prims.append(_can(x, z, r, rng.u(0.08, 0.2), top_y, rng.color()))
    elif name == "kitchen":
        prims += _room(zw, side_x=-1.1 if view == "far" else -0.75)
        top = -0.9
        depth = 0.6
        cz = zw - depth / 2
        prims.append(Box((0.1, top / 2 + 0.02, cz), (2.2, -top - 0.04, depth), color=_WHITE))  # counter body
        prims.append(Box((0.1, top + 0.02, cz - 0.015), (2.24, 0.04, depth + 0.03), color=_WOOD))  # worktop (3 cm overhang)
        ndoor = 4
        wdoor = 2.2 / ndoor
        for k in range(ndoor):  # cupboard doors on the counter front
            x = 0.1 - 1.1 + wdoor * (k + 0.5)
            prims.append(Box((x, (top + 0.04) / 2 + 0.02 + 0.03, zw - depth - 0.01), (wdoor - 0.04, -top - 0.18, 0.02),
                             color=rng.color()))
        # wall cabinets (visible in the far view)
        prims.append(Box((0.1, -1.85, zw - 0.175), (1.6, 0.7, 0.35), color=_WHITE))
        for x, z, r in _place(rng, rng.i(2, 3), (-0.8, 1.0), (zw - depth + 0.05, zw - 0.05), (0.03, 0.06)):
            prims.append(_can(x, z, r, rng.u(0.1, 0.2), top, rng.color()))
    elif name == "office":
        prims += _room(zw)
        top_y = -0.72
        dz = zw - 0.1 - 0.35
        prims.append(Box((0.0, top_y + 0.015, dz), (1.4, 0.03, 0.7), color=_WOOD))  # desk top
        for ex in (-1, 1):  # side panels
            prims.append(Box((ex * 0.66, (top_y + 0.03) / 2, dz), (0.03, -top_y - 0.03, 0.66), color=_WOOD))
        # monitor (thin box on a foot) and boxes on the desk
        mx = rng.u(-0.2, 0.2)
        prims.append(Box((mx, top_y - 0.25, dz + 0.2), (0.55, 0.33, 0.03), color=(0.1, 0.1, 0.12)))
        prims.append(Box((mx, top_y - 0.0425, dz + 0.2), (0.08, 0.085, 0.06), color=(0.2, 0.2, 0.22)))  # its stand
        for x, z, r in _place(rng, rng.i(1, 2), (-0.65, 0.65), (dz - 0.33, dz + 0.05), (0.06, 0.12)):
            hb = rng.u(0.05, 0.2)
            prims.append(Box((x, top_y - hb / 2, z), (1.4 * r, hb, 1.2 * r), R=rot_y(rng.u(-0.5, 0.5)), color=rng.color()))
        # floor box and bin (cylinder)
        fb = rng.u(0.25, 0.4)
        prims.append(Box((rng.u(0.95, 1.1) if view == "far" else rng.u(0.25, 0.35), -fb / 2, zw - 0.5), (0.35, fb, 0.3), R=rot_y(rng.u(-0.3, 0.3)), color=rng.color()))
        bx = rng.u(-1.1, -0.95) if view == "far" else rng.u(-0.4, -0.3)
        prims.append(Cylinder((bx, 0.0, zw - rng.u(0.3, 0.5)), (0, -1, 0), rng.u(0.12, 0.15), rng.u(0.3, 0.35),
                              color=rng.color()))
    else:  # cupboard
        prims += _room(zw)
        sd = 0.4
        cz = zw - sd / 2
        width = rng.u(0.9, 1.2)
        hgt = 1.9
        for ex in (-1, 1):
            prims.append(Box((ex * (width / 2 + 0.01), -hgt / 2, cz), (0.02, hgt, sd), color=_WOOD))
        shelves = [-0.05, -0.45, -0.85, -1.25, -1.65]
        for y in shelves:
            prims.append(Box((0.0, y - 0.01, cz + 0.01), (width, 0.02, sd - 0.02), color=_WOOD))  # 2 cm behind the sides
        for y in shelves[1:4]:
            for x, z, r in _place(rng, rng.i(1, 3), (-width / 2, width / 2), (zw - sd + 0.02, zw - 0.02), (0.03, 0.08)):
                if rng.u(0, 1) < 0.5:
                    prims.append(_can(x, z, r, rng.u(0.08, 0.22), y - 0.02, rng.color()))
                else:
                    hb = rng.u(0.08, 0.25)
                    prims.append(Box((x, y - 0.02 - hb / 2, z), (1.6 * r, hb, 1.4 * r), color=rng.color()))
    return Scene(prims, K=None, H=H, W=W, T_wc=camera_pose(h, tilt, z=0.0), name=f"{name}/{view}/{seed}")


def gt_segments(rendered: Rendered, b: int = 0) -> list:
    """Ground truth of frame ``b`` as :class:`env3d_torch.Segment` records (the segmentation output
    format): ``id`` = instance id, ``cls``, ``n_pixels``, ``centroid (3,)`` of the visible points and the
    exact camera-frame ``params`` (planes ``normal``/``d``, cylinders ``axis``/``origin``/``radius``/
    ``height (2,)``, spheres ``center``/``radius``; tensors in the rendered dtype), ``extra`` holding
    ``group`` and ``kind``."""
    from ..types import Segment

    if not isinstance(rendered, Rendered):
        raise TypeError(f"rendered must be a Rendered, got {type(rendered).__name__}")
    b = check_int(b, "b", 0)
    if b >= rendered.B:
        raise ValueError(f"b must be < {rendered.B}, got {b}")
    dt = rendered.depth.dtype
    inst = rendered.instance[b].reshape(-1)
    pts = rendered.points[b].reshape(3, -1)
    out = []
    for i, e in sorted(rendered.instances[b].items()):
        m = inst == i
        params = {}
        for k, v in e["params"].items():
            params[k] = v.to(dt) if isinstance(v, Tensor) else torch.tensor(v, dtype=dt)
        out.append(Segment(id=int(i), cls=e["cls"], n_pixels=int(e["n_pixels"]), centroid=pts[:, m].mean(1),
                           params=params, extra={"group": e["group"], "kind": e["kind"]}))
    return out


GT_CONNECT = ("visible", "core")


def gt_regions(rendered: Rendered, b: int = 0, valid: Tensor | None = None, s_min: int = 150,
               connect: str = "visible", min_extent: int = 2) -> tuple[Tensor, dict]:
    """Ground-truth regions of frame ``b`` for the range-segmentation comparison (Hoover et al. 1996).

    A region is the pixels of one instance that have depth (``valid``: the noisy frame's validity,
    default the rendered one) and are not EDGE / CORNER (the crease bands, which the comparison does
    not score). Which pixels form one region:

    * ``connect="visible"`` (default): one 4-connected visible patch of the instance, connectivity
      taken over all its pixels with depth, the crease bands included; the bands are removed after.
      A face seen as one connected surface is one region, as a person counting a scene's segments
      sees it (the source's Table 6.7 counts segments per scene), even where only a strip narrower
      than two bands joins its parts (a cupboard side panel's inner face in front of a shelf).
    * ``connect="core"``: the 4-connected components of the instance after removing the bands: such a
      face counts as several regions.

    Regions with fewer than ``s_min`` scored pixels are not counted (the source's minimum segment),
    nor regions of a visible patch (the instance's 4-connected pixels with depth, the bands included)
    that spans fewer than ``min_extent`` image rows or columns. The points of one image row (or
    column) lie on one fan of rays, which meets a face in one line: such a patch (a wall seen as one
    row at the image border) does not determine its plane. ``min_extent=1`` counts them.

    Args:
        rendered: the :func:`render` result. b: frame index. valid: optional ``(H,W)`` /
            ``(1,H,W)`` bool. s_min: px. connect: ``"visible"`` or ``"core"``. min_extent: px, >= 1.
    Returns:
        ``(H,W)`` int64 region image (``-1`` = none; ids ``0..R-1`` in instance order) and
        ``{region id: instance id}``.
    """
    import cv2
    import numpy as np

    from ..types import SurfaceClass

    if not isinstance(rendered, Rendered):
        raise TypeError(f"rendered must be a Rendered, got {type(rendered).__name__}")
    b = check_int(b, "b", 0)
    if b >= rendered.B:
        raise ValueError(f"b must be < {rendered.B}, got {b}")
    s_min = check_int(s_min, "s_min", 1)
    min_extent = check_int(min_extent, "min_extent", 1)
    if connect not in GT_CONNECT:
        raise ValueError(f"connect must be one of {GT_CONNECT}, got {connect!r}")
    inst = rendered.instance[b].cpu().numpy()
    H, W = inst.shape
    if valid is None:
        vis = rendered.valid[b, 0].cpu().numpy()
    else:
        if not isinstance(valid, Tensor) or valid.dtype != torch.bool:
            raise TypeError("valid must be a bool tensor")
        if valid.numel() != H * W:
            raise ValueError(f"valid must have {H}x{W} elements, got shape {tuple(valid.shape)}")
        vis = valid.reshape(H, W).cpu().numpy()
    sc = rendered.surface_class[b].cpu().numpy()
    seen = (inst >= 0) & vis
    keep = seen & (sc != int(SurfaceClass.EDGE)) & (sc != int(SurfaceClass.CORNER))
    reg = np.full((H, W), -1, np.int64)
    of: dict = {}
    for g in np.unique(inst[keep]):  # one OpenCV labelling per instance (the pixels are not looped over)
        mg = inst == g
        n_v, cc_v, st, _ = cv2.connectedComponentsWithStats((seen & mg).astype(np.uint8), connectivity=4)  # visible patches
        thin = np.nonzero((st[1:, cv2.CC_STAT_WIDTH] < min_extent) | (st[1:, cv2.CC_STAT_HEIGHT] < min_extent))[0] + 1
        if connect == "visible":
            n, cc = n_v, cc_v
        else:
            n, cc = cv2.connectedComponents((keep & mg).astype(np.uint8), connectivity=4)
        cc = np.where(keep & mg & ~np.isin(cc_v, thin), cc, 0)
        cnt = np.bincount(cc.reshape(-1), minlength=n)
        for k in np.nonzero(cnt[1:] >= s_min)[0] + 1:
            of[len(of)] = int(g)
            reg[cc == k] = len(of) - 1
    return torch.from_numpy(reg).to(rendered.instance.device), of


def render_sequence(
    scene: Scene,
    kind: str = "pan_tilt",
    n: int = 30,
    sensor: str | None = "structured_light",
    generator: torch.Generator | None = None,
    batch: int = 8,
    rate_hz: float = 30.0,
    H: int | None = None,
    W: int | None = None,
    sensor_kw: dict | None = None,
    dtype: torch.dtype = torch.float32,
    **traj_kw,
):
    """Render a camera sequence through ``scene`` with a sensor model.

    Args:
        scene: the scene; its ``T_wc`` is the trajectory's start/base pose (``T0``) unless given.
        kind: trajectory kind (see :func:`trajectory`); ``traj_kw`` go to it.
        n: number of frames.
        sensor: ``"structured_light"`` (:func:`structured_light_noise` with shadows, baseline 7.5 cm),
            ``"tof"`` (:func:`tof_sensor`) or ``None`` (exact depth).
        generator: seeds the trajectory and the sensor noise (one derived generator per frame, so the
            result does not depend on ``batch``).
        batch: frames rendered at once (memory: ~ 0.5 GB per 640x480 frame batch of 8).
        sensor_kw: extra keyword arguments for the sensor function.

    Returns:
        ``(frames, gt)``: :class:`env3d_torch.Frames` (with colour, timestamps, amplitude for ToF) and a
        dict with ``T_wc (n,4,4)`` float64, ``timestamps (n,)``, ``depth`` (exact, ``(n,1,H,W)``),
        ``instance (n,H,W)``, ``surface_class (n,H,W)``, ``normals (n,3,H,W)``, ``instances`` (list) and,
        for ToF, ``noise_mask (n,1,H,W)``.
    """
    from ..frames import Frames

    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a Scene, got {type(scene).__name__}")
    if sensor not in ("structured_light", "tof", None):
        raise ValueError(f"sensor must be 'structured_light', 'tof' or None, got {sensor!r}")
    n = check_int(n, "n", 1)
    batch = check_int(batch, "batch", 1)
    traj_kw.setdefault("T0", scene.T_wc)
    T, ts = trajectory(kind, n, rate_hz=rate_hz, generator=generator, **traj_kw)
    skw = dict(sensor_kw or {})
    depth, color, amp, inst, cls, nrm, exact, masks, instances, Ks = [], [], [], [], [], [], [], [], [], []
    # one noise generator per frame, seeded from `generator`: the result does not depend on `batch`
    seeds = torch.randint(0, 2**62, (n,), generator=generator).tolist()
    for s in range(0, n, batch):
        r = render(scene, T_wc=T[s: s + batch], H=H, W=W, dtype=dtype)
        exact.append(r.depth)
        gens = [torch.Generator().manual_seed(int(x)) for x in seeds[s: s + batch]]
        if sensor == "structured_light":
            kw = {"baseline": 0.075, **skw}
            Kd = r.K.to(dtype)
            d = torch.cat([structured_light_noise(r.depth[k: k + 1], gens[k], normals=r.normals[k: k + 1],
                                                  points=r.points[k: k + 1], K=Kd[k: k + 1], **kw) for k in range(r.B)])
        elif sensor == "tof":
            outs = [tof_sensor(r[k], gens[k], **skw) for k in range(r.B)]
            d = torch.cat([o[0] for o in outs])
            amp.append(torch.cat([o[1] for o in outs]))
            masks.append(torch.cat([o[2] for o in outs]))
        else:
            d = r.depth
        depth.append(d)
        color.append(r.color)
        inst.append(r.instance)
        cls.append(r.surface_class)
        nrm.append(r.normals)
        instances += r.instances
        Ks.append(r.K)
    frames = Frames.from_depth(torch.cat(depth), torch.cat(Ks).to(dtype), color=torch.cat(color),
                               amplitude=torch.cat(amp) if amp else None, timestamps=ts)
    gt = {"T_wc": T, "timestamps": ts, "depth": torch.cat(exact), "instance": torch.cat(inst),
          "surface_class": torch.cat(cls), "normals": torch.cat(nrm), "instances": instances}
    if masks:
        gt["noise_mask"] = torch.cat(masks)
    return frames, gt
