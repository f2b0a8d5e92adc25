"""Point features on ordered clouds and surface classification (SPEC 4.5, Algorithms 5-7).

Neighbourhoods are ordered pixel masks (Algorithm 1) intersected with a metric ball: a neighbour
``q`` of ``p`` counts when both are valid (with a normal) and ``|q - p| < r_f`` (metres). The
pixel radius of the mask is ``pixel_radius`` or, by default, ``ceil(r_f fx / z_ref)`` with
``z_ref`` the 5th-percentile depth of the batch (so the ball of the nearest points fits in the
mask), capped at ``max_pixel_radius``; the mask is the lattice of step ``pixel_step`` (default
``ceil(R / 4)``, at most 9x9 = 80 offsets). Loops run over mask offsets only; every per-pixel
step is a vectorised torch op, batched over ``(B, ., H, W)``.

- :func:`principal_curvatures` (Algorithm 6): project neighbour normals on the tangent plane,
  PCA of the projections -> ``c_max``, ``c_min`` (dimensionless eigenvalues) and the direction.
- :func:`rsd` (Algorithm 5): min/max normal angle per distance bin, regression ``d = r alpha``
  -> ``r_min``, ``r_max`` (metres, capped at ``plane_radius``).
- :func:`fpfh` (Algorithm 7): Darboux-frame angles, 3 x 11 bins, SPFH + weighted neighbour SPFHs.
- :func:`classify_points`: thresholds of Table 6.4 -> :class:`~env3d_torch.types.SurfaceClass`.

Every public function takes ``num_threads`` (default 1): torch's intra-op threads during the call,
restored afterwards (``None`` leaves the setting). On the shared development CPU even tiny ops took
~15 ms with two threads (a descheduled OpenMP worker stalls each op) and microseconds with one.
"""
from __future__ import annotations

import math
import pathlib
from typing import Any

import torch
from torch import Tensor

from ._checks import check_int, check_points, check_positive, check_shape, check_tensor
from .neighborhood import pad_image, search_mask, shifted
from .normals import _threads, sym3_eig
from .types import SurfaceClass

__all__ = ["principal_curvatures", "rsd", "fpfh", "classify_points", "feature_mask", "PRESETS", "load_preset"]

# Table 6.4 (near <= 1.8 m / far <= 3.0 m scenes). PC thresholds compare c_max (SPEC: "r_min (c_max)
# separates edges / curved / planes"); their SPEC name is c_min_low / c_min_high.
PRESETS: dict[str, dict[str, dict[str, float]]] = {
    "near": {
        "rsd": {"r_n": 0.03, "r_f": 0.03, "r_min_low": 0.035, "r_min_high": 0.08, "x_cy_s": 4.75, "x_e_co": 3.5},
        "pc": {"r_n": 0.03, "r_f": 0.03, "c_min_low": 0.02, "c_min_high": 0.09, "x_cy_s": 7.0, "x_e_co": 2.75},
        "fpfh": {"r_n": 0.03, "r_f": 0.055},
    },
    "far": {
        "rsd": {"r_n": 0.045, "r_f": 0.045, "r_min_low": 0.09, "r_min_high": 0.09, "x_cy_s": 4.75, "x_e_co": 3.5},
        "pc": {"r_n": 0.045, "r_f": 0.045, "c_min_low": 0.12, "c_min_high": 0.12, "x_cy_s": 7.0, "x_e_co": 2.75},
        "fpfh": {"r_n": 0.05, "r_f": 0.07},
    },
}


def load_preset(preset: str, method: str) -> dict[str, float]:
    """Thresholds of a preset: ``configs/features/<preset>.yaml`` when present, else Table 6.4."""
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    if method not in PRESETS[preset]:
        raise ValueError(f"method must be one of {sorted(PRESETS[preset])}, got {method!r}")
    out = dict(PRESETS[preset][method])
    path = pathlib.Path(__file__).resolve().parent.parent / "configs" / "features" / f"{preset}.yaml"
    if path.exists():
        try:
            import yaml  # hydra-core depends on PyYAML

            data = yaml.safe_load(path.read_text()) or {}
            out.update({k: float(v) for k, v in (data.get(method) or {}).items()})
        except Exception:  # a broken config file must not break classification
            pass
    return out


# --------------------------------------------------------------------------- neighbourhoods
def _check_inputs(points: Tensor, normals: Tensor, valid: Tensor | None) -> Tensor:
    check_points(points)
    check_points(normals, "normals")
    if normals.shape != points.shape:
        raise ValueError(f"normals must have the shape of points {tuple(points.shape)}, got {tuple(normals.shape)}")
    B, _, H, W = points.shape
    if valid is None:
        valid = (points[:, 2:3] > 0) & ((normals * normals).sum(1, keepdim=True) > 0)
    else:
        check_tensor(valid, "valid")
        if valid.dtype != torch.bool:
            raise TypeError(f"valid must be a bool tensor, got {valid.dtype}")
        check_shape(valid, "valid", (B, 1, H, W))
        valid = valid & (points[:, 2:3] > 0) & ((normals * normals).sum(1, keepdim=True) > 0)
    return valid


def feature_mask(
    points: Tensor,
    valid: Tensor,
    r_f: float,
    fx: float | Tensor | None = None,
    pixel_radius: int | None = None,
    pixel_step: int | None = None,
    max_pixel_radius: int = 12,
) -> tuple[list[tuple[int, int]], int]:
    """Pixel mask for a metric radius ``r_f``: ``(offsets, R)`` (see the module docstring)."""
    if pixel_radius is None:
        if fx is None:
            raise TypeError("fx (focal length, pixels) is needed when pixel_radius is not given")
        z = points[:, 2][valid[:, 0]].detach()
        fxv = float(fx.max()) if isinstance(fx, Tensor) else float(fx)
        zref = float(torch.quantile(z.float()[:: max(1, z.numel() // 100000)], 0.05)) if z.numel() else 1.0
        R = int(math.ceil(r_f * fxv / max(zref, 1e-6)))
        R = max(1, min(R, check_int(max_pixel_radius, "max_pixel_radius", 1)))
    else:
        R = check_int(pixel_radius, "pixel_radius", 1)
    s = check_int(pixel_step, "pixel_step", 1) if pixel_step is not None else max(1, math.ceil(R / 4))
    s = min(s, R)
    offs = [tuple(o) for o in search_mask(R, s, s).tolist()]
    return offs, R


def _neighbors(points: Tensor, normals: Tensor, valid: Tensor, offs, R: int, r_f: float):
    """Yield ``(du, dv, q, m, g)`` per offset: neighbour points/normals and the gate
    ``valid_p & valid_q & |q - p| < r_f`` (``(B,1,H,W)`` bool)."""
    B, _, H, W = points.shape
    Pp = pad_image(points, R)
    Np = pad_image(normals, R)
    Vp = pad_image(valid, R)
    r2 = r_f * r_f
    for du, dv in offs:
        q = shifted(Pp, R, du, dv, H, W)
        m = shifted(Np, R, du, dv, H, W)
        d = q - points
        g = shifted(Vp, R, du, dv, H, W) & valid & ((d * d).sum(1, keepdim=True) < r2)
        yield du, dv, q, m, d, g


def _dot(a: Tensor, b: Tensor) -> Tensor:
    return (a * b).sum(1, keepdim=True)


def _eigvec(C: Tensor, lam: Tensor) -> Tensor:
    """Unit eigenvector of symmetric ``C`` ``(..., 6)`` for eigenvalue ``lam`` ``(...)``."""
    a00, a11, a22, a01, a02, a12 = C.unbind(-1)
    r0 = torch.stack([a00 - lam, a01, a02], -1)
    r1 = torch.stack([a01, a11 - lam, a12], -1)
    r2 = torch.stack([a02, a12, a22 - lam], -1)
    cs = [torch.linalg.cross(r0, r1, dim=-1), torch.linalg.cross(r0, r2, dim=-1), torch.linalg.cross(r1, r2, dim=-1)]
    ns = [(c * c).sum(-1, keepdim=True) for c in cs]
    best, nb = cs[0], ns[0]
    for c, n in zip(cs[1:], ns[1:]):
        best = torch.where(n > nb, c, best)
        nb = torch.maximum(nb, n)
    tiny = torch.finfo(C.dtype).tiny ** 0.5
    return best * torch.rsqrt(nb.clamp_min(tiny * tiny))


def _fx(K):
    return None if K is None else K[:, 0, 0]


# --------------------------------------------------------------------------- principal curvatures
def principal_curvatures(
    points: Tensor,
    normals: Tensor,
    valid: Tensor | None = None,
    r_f: float = 0.03,
    K: Tensor | None = None,
    pixel_radius: int | None = None,
    pixel_step: int | None = None,
    max_pixel_radius: int = 12,
    min_neighbors: int = 3,
    num_threads: int | None = 1,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Principal curvatures (Algorithm 6, 6.35-6.38).

    Args:
        points: ``(B, 3, H, W)`` metres; normals: ``(B, 3, H, W)`` unit (0 = none).
        valid: ``(B, 1, H, W)`` bool (default: point and normal present).
        r_f: feature radius in metres.
        K: ``(B, 3, 3)`` intrinsics (for the pixel radius; or give ``pixel_radius``).
        pixel_radius, pixel_step, max_pixel_radius: the pixel mask (module docstring).
        min_neighbors: fewest neighbours for a feature.

    Returns:
        ``c_max`` ``(B,1,H,W)``, ``c_min`` ``(B,1,H,W)`` (eigenvalues of the covariance of the
        projected normals, dimensionless), ``direction`` ``(B,3,H,W)`` unit direction of max
        curvature, ``ok`` ``(B,1,H,W)`` bool. Zeros where not ok. Differentiable.
    """
    with _threads(num_threads):
        valid = _check_inputs(points, normals, valid)
        r_f = check_positive(r_f, "r_f")
        offs, R = feature_mask(points, valid, r_f, _fx(K), pixel_radius, pixel_step, max_pixel_radius)
        B, _, H, W = points.shape
        n = normals
        cnt = valid.to(points.dtype)  # the point itself: m = (I - n n^T) n = 0
        s1 = torch.zeros_like(points)
        s2 = points.new_zeros(B, 6, H, W)
        for _, _, q, m, d, g in _neighbors(points, normals, valid, offs, R, r_f):
            proj = m - _dot(n, m) * n
            proj = torch.where(g, proj, 0.0)
            cnt = cnt + g.to(points.dtype)
            s1 = s1 + proj
            x, y, z = proj[:, 0], proj[:, 1], proj[:, 2]
            s2 = s2 + torch.stack([x * x, y * y, z * z, x * y, x * z, y * z], 1)
        ok = valid & (cnt >= min_neighbors + 1)
        c = cnt.clamp_min(1)
        mu = s1 / c
        C = s2 / c - torch.stack([mu[:, 0] ** 2, mu[:, 1] ** 2, mu[:, 2] ** 2, mu[:, 0] * mu[:, 1], mu[:, 0] * mu[:, 2], mu[:, 1] * mu[:, 2]], 1)
        dummy = torch.tensor([3.0, 2.0, 1.0, 0.0, 0.0, 0.0], dtype=C.dtype, device=C.device).view(1, 6, 1, 1)
        C = torch.where(ok, C, dummy)
        Cl = C.permute(0, 2, 3, 1)
        lam, _ = sym3_eig(Cl)
        d1 = _eigvec(Cl, lam[..., 0]).permute(0, 3, 1, 2)
        zero = torch.zeros((), dtype=points.dtype, device=points.device)
        c_max = torch.where(ok, lam[..., 0].unsqueeze(1).clamp_min(0), zero)
        c_min = torch.where(ok, lam[..., 1].unsqueeze(1).clamp_min(0), zero)
        return c_max, c_min, torch.where(ok, d1, zero), ok


# --------------------------------------------------------------------------- RSD
def rsd(
    points: Tensor,
    normals: Tensor,
    valid: Tensor | None = None,
    r_f: float = 0.03,
    n_bins: int = 5,
    plane_radius: float = 1.0,
    K: Tensor | None = None,
    pixel_radius: int | None = None,
    pixel_step: int | None = None,
    max_pixel_radius: int = 12,
    min_neighbors: int = 3,
    num_threads: int | None = 1,
) -> tuple[Tensor, Tensor, Tensor]:
    """Radius-based surface descriptor (Algorithm 5, 6.32-6.34).

    Per neighbour: normal angle ``alpha = acos(n_p . n_q)`` and distance ``d = |q - p|``; ``n_bins``
    distance bins on ``[0, d_max = r_f)``, min and max angle per bin; regression through the
    origin of ``d_m = d_max (m + 0.5) / n`` on the angles (6.34): ``r = sum d_m alpha_m /
    sum alpha_m^2`` over the occupied bins. Max angles give ``r_min``, min angles ``r_max``.

    Args:
        points, normals, valid, K, pixel_radius, pixel_step, max_pixel_radius, min_neighbors: as
            :func:`principal_curvatures`.
        r_f: feature radius (= ``d_max``), metres.
        n_bins: distance bins (source: 5).
        plane_radius: cap for radii in metres (a plane has infinite radius; PCL caps at 0.2 m, here
            1 m so that r_max / r_min can exceed x_cy_s = 4.75 for cylinders up to 0.2 m).

    Returns:
        ``r_min``, ``r_max`` ``(B, 1, H, W)`` metres (``plane_radius`` where flat, 0 where not
        ok) and ``ok`` ``(B, 1, H, W)``.
    """
    with _threads(num_threads):
        valid = _check_inputs(points, normals, valid)
        r_f = check_positive(r_f, "r_f")
        n_bins = check_int(n_bins, "n_bins", 1)
        plane_radius = check_positive(plane_radius, "plane_radius")
        offs, R = feature_mask(points, valid, r_f, _fx(K), pixel_radius, pixel_step, max_pixel_radius)
        B, _, H, W = points.shape
        big = torch.full((B, n_bins, H, W), 10.0, dtype=points.dtype, device=points.device)
        amin = big
        amax = torch.full_like(big, -1.0)
        cnt = torch.zeros_like(points[:, :1])
        bins = torch.arange(n_bins, device=points.device).view(1, -1, 1, 1)
        for _, _, q, m, d, g in _neighbors(points, normals, valid, offs, R, r_f):
            c = _dot(normals, m).clamp(-1 + 1e-7, 1 - 1e-7)
            alpha = torch.acos(c)
            dist = (d * d).sum(1, keepdim=True).clamp_min(1e-30).sqrt()
            b = (dist * (n_bins / r_f)).floor().long().clamp(0, n_bins - 1)
            hit = g & (b == bins)  # (B, n_bins, H, W)
            amin = torch.where(hit, torch.minimum(amin, alpha), amin)
            amax = torch.where(hit, torch.maximum(amax, alpha), amax)
            cnt = cnt + g.to(points.dtype)
        occ = amax >= 0
        dm = (bins.to(points.dtype) + 0.5) * (r_f / n_bins)
        zero = torch.zeros((), dtype=points.dtype, device=points.device)

        def radius(a):
            a = torch.where(occ, a, zero)
            num = (dm * a).sum(1, keepdim=True)
            den = (a * a).sum(1, keepdim=True)
            r = torch.where(den > 0, num / torch.where(den > 0, den, torch.ones_like(den)), torch.full_like(den, plane_radius))
            return r.clamp(max=plane_radius)

        ok = valid & (cnt >= min_neighbors)
        r_min = torch.where(ok, radius(amax), zero)
        r_max = torch.where(ok, radius(amin), zero)
        return r_min, r_max, ok


# --------------------------------------------------------------------------- FPFH
def _pair_features(p, n, q, m):
    """Darboux-frame features ``(f0 = atan2 angle, f1 = v . n_t, f2 = u . d / |d|)`` of pairs
    (Open3D's ComputePairFeatures convention), each ``(B,1,H,W)``."""
    d = q - p
    f3 = (d * d).sum(1, keepdim=True).clamp_min(1e-30).sqrt()
    a1 = _dot(n, d) / f3
    a2 = _dot(m, d) / f3
    swap = a1.abs() < a2.abs()  # acos|a1| > acos|a2|
    ns = torch.where(swap, m, n)
    nt = torch.where(swap, n, m)
    dd = torch.where(swap, -d, d)
    f2 = torch.where(swap, -a2, a1)
    v = torch.linalg.cross(dd, ns, dim=1)
    vn = (v * v).sum(1, keepdim=True).clamp_min(1e-30).sqrt()
    v = v / vn
    w = torch.linalg.cross(ns, v, dim=1)
    f1 = _dot(v, nt)
    f0 = torch.atan2(_dot(w, nt), _dot(ns, nt))
    return f0, f1, f2


def fpfh(
    points: Tensor,
    normals: Tensor,
    valid: Tensor | None = None,
    r_f: float = 0.055,
    K: Tensor | None = None,
    pixel_radius: int | None = None,
    pixel_step: int | None = None,
    max_pixel_radius: int = 12,
    weight_power: int = 1,
    normalize: bool = False,
    num_threads: int | None = 1,
) -> tuple[Tensor, Tensor]:
    """Fast point feature histograms (Algorithm 7, 6.39-6.46): ``(B, 33, H, W)`` and ``ok``.

    SPFH of every point: the three Darboux-frame angles to each neighbour within ``r_f``, 11 bins
    each, incremented by ``100 / k``. FPFH ``= SPFH(p) + 1/k sum_i SPFH(p_i) / w_i`` with
    ``w_i = |p - p_i|^weight_power`` (6.45/6.46: power 1). With ``weight_power=2, normalize=True``
    each 11-bin block of the neighbour sum is rescaled to 100 instead of the ``1/k`` factor:
    Open3D's ``compute_fpfh_feature`` convention (used by the tests as the reference).
    Histograms are counts (no gradient).
    """
    with _threads(num_threads):
        valid = _check_inputs(points, normals, valid)
        r_f = check_positive(r_f, "r_f")
        weight_power = check_int(weight_power, "weight_power", 0)
        offs, R = feature_mask(points, valid, r_f, _fx(K), pixel_radius, pixel_step, max_pixel_radius)
        B, _, H, W = points.shape
        with torch.no_grad():
            P, N = points.detach(), normals.detach()
            spfh = P.new_zeros(B, 33, H, W)
            cnt = P.new_zeros(B, 1, H, W)
            gates = []
            for _, _, q, m, d, g in _neighbors(P, N, valid, offs, R, r_f):
                f0, f1, f2 = _pair_features(P, N, q, m)
                i0 = (11 * (f0 + math.pi) / (2 * math.pi)).floor().clamp(0, 10).long()
                i1 = (11 * (f1 + 1) * 0.5).floor().clamp(0, 10).long() + 11
                i2 = (11 * (f2 + 1) * 0.5).floor().clamp(0, 10).long() + 22
                gf = g.to(P.dtype)
                for idx in (i0, i1, i2):
                    spfh.scatter_add_(1, idx, gf)
                cnt += gf
                gates.append(g)
            spfh = spfh * torch.where(cnt > 0, 100.0 / cnt.clamp_min(1), torch.zeros_like(cnt))
            Sp = pad_image(spfh, R)
            acc = torch.zeros_like(spfh)
            Pp = pad_image(P, R)
            for (du, dv), g in zip(offs, gates):
                d = shifted(Pp, R, du, dv, H, W) - P
                dist = (d * d).sum(1, keepdim=True)
                w = dist.clamp_min(1e-30) ** (weight_power / 2.0)
                acc += torch.where(g & (dist > 0), shifted(Sp, R, du, dv, H, W) / w, 0.0)
            if normalize:
                blocks = acc.view(B, 3, 11, H, W)
                s = blocks.sum(2, keepdim=True)
                acc = (blocks * torch.where(s > 0, 100.0 / s.clamp_min(1e-30), torch.zeros_like(s))).view(B, 33, H, W)
            else:
                acc = acc / cnt.clamp_min(1)
            out = spfh + acc
            ok = valid & (cnt > 0)
            out = torch.where(ok, out, 0.0)
        return out, ok


# --------------------------------------------------------------------------- classification
def _classify(measure: Tensor, ratio: Tensor, ok: Tensor, low: float, high: float, x_cy_s: float, x_e_co: float, plane_above: bool) -> Tensor:
    """Table 6.4 decision regions (Figure 6.23). ``measure`` is ``c_max`` (PC, plane below
    ``low``) or ``r_min`` (RSD, plane above ``high``); ``ratio`` is ``c_max/c_min`` or
    ``r_max/r_min``."""
    if plane_above:  # RSD: large radius = flat
        plane = measure > high
        sharp = measure < low
    else:  # PC: small curvature = flat
        plane = measure < low
        sharp = measure > high
    curved = ~plane & ~sharp
    lab = torch.full(measure.shape, int(SurfaceClass.OTHER), dtype=torch.int64, device=measure.device)
    lab = torch.where(plane, int(SurfaceClass.PLANE), lab)
    lab = torch.where(sharp & (ratio > x_e_co), int(SurfaceClass.EDGE), lab)
    lab = torch.where(sharp & (ratio <= x_e_co), int(SurfaceClass.CORNER), lab)
    lab = torch.where(curved & (ratio > x_cy_s), int(SurfaceClass.CYLINDER), lab)
    lab = torch.where(curved & (ratio <= x_cy_s), int(SurfaceClass.SPHERE), lab)
    return torch.where(ok, lab, -1)


def classify_points(
    frames: Any,
    normals: Tensor | None = None,
    valid: Tensor | None = None,
    method: str = "pc",
    preset: str = "near",
    K: Tensor | None = None,
    num_threads: int | None = 1,
    **overrides,
) -> Tensor:
    """Classify every pixel into PLANE / EDGE / CORNER / CYLINDER / SPHERE (Table 6.4).

    Args:
        frames: :class:`~env3d_torch.Frames`, or points ``(B, 3, H, W)`` (then give ``normals``
            and ``K`` or ``pixel_radius``).
        normals: ``(B, 3, H, W)``; default: NNB normals with a pixel radius of ``r_n`` metres at the
            batch's median depth (``round(r_n fx / z_med)``, 1..12 px).
        valid: ``(B, 1, H, W)`` bool.
        method: ``"pc"`` (principal curvatures, the source's choice) or ``"rsd"``.
        preset: ``"near"`` (scenes <= 1.8 m) or ``"far"`` (<= 3 m): Table 6.4 values, read from
            ``configs/features/<preset>.yaml``.
        K: ``(B, 3, 3)`` intrinsics when ``frames`` is a points tensor.
        num_threads: torch threads during the call (``None``: leave as is).
        **overrides: ``r_n``, ``r_f`` (m), thresholds ``c_min_low``, ``c_min_high`` (PC, on
            ``c_max``), ``r_min_low``, ``r_min_high`` (RSD, m), ``x_cy_s``, ``x_e_co``, and the
            mask options ``pixel_radius``, ``pixel_step``, ``max_pixel_radius``.

    Returns:
        ``(B, H, W)`` int64 :class:`SurfaceClass` values, ``-1`` where no feature.
    """
    from .camera import unproject
    from .frames import Frames
    from .normals import normals_nnb

    if method not in ("pc", "rsd"):
        raise ValueError(f"method must be 'pc' or 'rsd', got {method!r}")
    params = load_preset(preset, method)
    mask_keys = ("pixel_radius", "pixel_step", "max_pixel_radius")
    for k in overrides:
        if k not in params and k not in mask_keys:
            raise TypeError(f"classify_points(method={method!r}) got an unexpected keyword argument {k!r}")
    params.update({k: v for k, v in overrides.items() if k not in mask_keys})
    mask_kw = {k: v for k, v in overrides.items() if k in mask_keys}
    with _threads(num_threads):
        if isinstance(frames, Frames):
            points = unproject(frames)
            K = frames.K
            v0 = frames.valid
        elif isinstance(frames, Tensor):
            points = frames
            check_points(points)
            v0 = points[:, 2:3] > 0
        else:
            raise TypeError(f"frames must be Frames or a (B,3,H,W) points tensor, got {type(frames).__name__}")
        if valid is not None:
            v0 = v0 & valid
        if normals is None:
            if K is None:
                raise TypeError("K is needed to compute normals from a points tensor (or pass normals)")
            z = points[:, 2][v0[:, 0]]
            zmed = float(z.median()) if z.numel() else 1.0
            rpx = int(min(12, max(1, round(params["r_n"] * float(K[:, 0, 0].max()) / max(zmed, 1e-6)))))
            step = max(1, math.ceil(rpx / 4))
            rpx = (rpx // step) * step
            normals, nv = normals_nnb(points, v0, radius=rpx, s_f=step, s_p=step, K=K, num_threads=None)
            v0 = v0 & nv
        if method == "pc":
            c_max, c_min, _, ok = principal_curvatures(points, normals, v0, r_f=params["r_f"], K=K, num_threads=None, **mask_kw)
            ratio = c_max / c_min.clamp_min(1e-12)
            lab = _classify(c_max, ratio, ok, params["c_min_low"], params["c_min_high"], params["x_cy_s"], params["x_e_co"], False)
        else:
            r_min, r_max, ok = rsd(points, normals, v0, r_f=params["r_f"], K=K, num_threads=None, **mask_kw)
            ratio = r_max / r_min.clamp_min(1e-12)
            lab = _classify(r_min, ratio, ok, params["r_min_low"], params["r_min_high"], params["x_cy_s"], params["x_e_co"], True)
    return lab[:, 0]
