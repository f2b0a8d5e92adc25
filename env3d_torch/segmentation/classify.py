"""Classification of segments by the PCA of their normals (source: Algorithm 9, CLASSIFY), and
the curved-surface stage of GRG (components no plane explains -> plane / cylinder / other).

Normal scatter ``M = 1/N sum n n^T`` with eigenvalues ``l1 <= l2 <= l3``:

* plane: normals concentrated, ``l2 / l3 < plane_ratio`` (the source's ratios ``l3/l2``, ``l3/l1``
  above a threshold);
* cylinder: normals on a great circle, ``l1 / l2 < cyl_ratio``; the axis is the eigenvector of
  ``l1`` and the circle fit of the points projected along the axis must explain the points within
  the noise;
* otherwise other ("complex").
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from torch import Tensor


# Cylinder tests (keyword arguments of segment(), see configs/segmentation/default.yaml):
# ``cyl_share``: a cylinder hypothesis must explain (within ``k_px`` noise) this share of its
# component, like a plane must (a crease of two planes or a narrow strip is only partly a cylinder);
# ``cyl_convex``: share of a cylinder's points whose radial direction faces the camera (only the
# outside of a cylinder is visible, so a real one has ~all; the rest is silhouette noise);
# ``curved_rms_ratio``: a curved fit replaces the plane only when its RMS is below this share of
# the plane's.
#: the cylinder fits (RANSAC circle, Gauss-Newton) use a regular subsample of at most this many points
_FIT_MAX = 2048
#: at most this many planes per frame are taken from complex components by sequential RANSAC
_RANSAC_PLANES = 24
#: ... and only in what is left of components of at most this many pixels (large complex surfaces stay "other")
_RANSAC_MAX_PX = 32768
#: plausible cylinder radii (m): a fit outside them is no cylinder (below: thinner than a Kinect pixel
#: footprint resolves; above: a surface this flat over a segment is a plane within the noise)
_CYL_R_MIN, _CYL_R_MAX = 0.003, 2.0
__all__ = ["normal_scatter", "classify_normals", "leftovers", "leftover_planes", "fit_cylinder", "quadric_test", "ransac_planes", "merge_cylinder_strips",
           "curved_plane_segments", "sphere_fit"]


def normal_scatter(normals: Tensor) -> tuple[Tensor, Tensor]:
    """Eigen-decomposition (ascending) of ``1/N sum n n^T`` for ``normals (N,3)``."""
    M = normals.T @ normals / max(normals.shape[0], 1)
    return torch.linalg.eigh(M)


def classify_normals(normals: Tensor, plane_ratio: float = 0.02, cyl_ratio: float = 0.25) -> tuple[int, dict]:
    """Class from the normals' PCA: 0 plane, 1 cylinder, 5 other; plus the eigenvalue ratios."""
    if normals.shape[0] < 3:
        return 5, {}
    from . import fits_jit as _fj

    if normals.device.type == "cpu" and normals.dtype == torch.float64 and not normals.requires_grad and _fj.available():
        # the same ratios in one compiled call (closed-form 3x3 eigenvalues; LAPACK's call overhead
        # was most of the time of this test)
        r_plane, r_cyl = _fj._normal_ratios_kernel(normals.contiguous().numpy())
    else:
        lam, _ = normal_scatter(normals)
        lam = lam.clamp_min(0)
        r_plane = float(lam[1] / lam[2].clamp_min(1e-12))
        r_cyl = float(lam[0] / lam[1].clamp_min(1e-12))
    info = {"ratio_plane": r_plane, "ratio_cyl": r_cyl}
    if r_plane < plane_ratio:
        return 0, info
    if r_cyl < cyl_ratio:
        return 1, info
    return 5, info


def fit_cylinder(pts: Tensor, normals: Tensor | None, tol: float, generator: torch.Generator | None = None,
                 axis: Tensor | None = None, inliers: bool = True):
    """Cylinder from points ``(N,3)`` and their normals ``(M,3)``: axis = smallest-eigenvalue
    eigenvector of the normals' scatter (or the given ``axis (3,)``), radius/origin by RANSAC circle
    + least squares on the points projected along the axis. Returns ``axis (3,), origin (3,),
    radius (), inliers (N,)`` (``None`` with ``inliers=False``: saves a pass over the points)."""
    from .ransac import ransac_circle

    if axis is None:
        lam, vec = normal_scatter(normals)
        a = vec[:, 0]
    else:
        a = axis
    n = pts.shape[0]
    st = -(-n // _FIT_MAX)  # the circle from at most _FIT_MAX points (a regular subsample)
    nxy = len(range(0, n, st))
    from . import fits_jit as _fj

    if (not inliers and nxy >= 3 and pts.device.type == "cpu" and pts.dtype == torch.float64 and _fj.available()
            and not (pts.requires_grad or a.requires_grad)):
        # the same fit in one compiled pass (the circle's draws first, as ransac_circle takes them)
        idx = torch.randint(0, nxy, (32, 3), generator=generator)
        sel = torch.randint(0, nxy, (384,), generator=generator).numpy() if nxy > 384 else np.zeros(0, np.int64)
        a_, o_, r_ = _fj._fit_cylinder_kernel(pts.numpy(), a.detach().to(torch.float64).numpy(), axis is None, st, idx.numpy(), sel, float(tol))
        return torch.from_numpy(a_), torch.from_numpy(o_), torch.tensor(r_, dtype=torch.float64), None
    if axis is not None:
        a = axis / axis.norm()
    tmp = torch.tensor([1.0, 0.0, 0.0], dtype=pts.dtype, device=pts.device)
    if float(a[0].abs()) > 0.9:
        tmp = torch.tensor([0.0, 1.0, 0.0], dtype=pts.dtype, device=pts.device)
    e1 = torch.linalg.cross(a, tmp)
    e1 = e1 / e1.norm()
    e2 = torch.linalg.cross(a, e1)
    c0 = pts.mean(0)
    q = pts - c0
    xy = torch.stack([q[::st] @ e1, q[::st] @ e2], -1)
    cc, r, _ = ransac_circle(xy, tol, generator=generator)
    o = c0 + cc[0] * e1 + cc[1] * e2
    inl = _cyl_residual(pts, a, o, r) < 2.5 * tol if inliers else None
    return a, o, r, inl


def _component_normals(P: Tensor, comp: Tensor, idx: Tensor, H: int, W: int, r: int = 3) -> Tensor:
    """Normals at pixels ``idx`` of one component from differences over ``r`` pixels inside it
    (points' dtype; on the CPU in one compiled pass, :func:`.rings._component_normals_kernel`,
    returned as float64, the same values to float rounding)."""
    if P.device.type == "cpu" and not P.requires_grad:
        from . import rings as _rk

        if _rk.available():
            return torch.from_numpy(_rk._component_normals_kernel(P.contiguous().numpy(), comp.contiguous().numpy(),
                                                                  idx.contiguous().numpy(), int(H), int(W), int(r)))
    cid = comp[idx]
    rr, cc = idx // W, idx % W
    ok = (cc >= r) & (cc < W - r) & (rr >= r) & (rr < H - r)
    idx, cid = idx[ok], cid[ok]
    ok = (comp[idx - r] == cid) & (comp[idx + r] == cid) & (comp[idx - r * W] == cid) & (comp[idx + r * W] == cid)
    idx = idx[ok]
    du = P[:, idx + r] - P[:, idx - r]
    dv = P[:, idx + r * W] - P[:, idx - r * W]
    n = torch.linalg.cross(dv.T, du.T)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-20)
    flip = (n * P[:, idx].T).sum(-1, keepdim=True) > 0
    return torch.where(flip, -n, n)


def _moments(pts: Tensor):
    return (torch.tensor(float(pts.shape[0]), dtype=torch.float64, device=pts.device), pts.sum(0), pts.T @ pts)


def _bin_moments(cid: Tensor, pts: Tensor, R: int):
    """Per-component counts, sums and raw second moments by bincount (``pts (3,N)`` float64).
    On the CPU without autograd in one compiled pass (:func:`.rings.bin_moments_numba`, the sums
    in the order of the points, as bincount)."""
    if pts.device.type == "cpu" and not pts.requires_grad:
        from . import rings as _rk

        if _rk.available():
            m0, m1, m2 = _rk.bin_moments_numba(cid.numpy(), pts.numpy(), R)
            return torch.from_numpy(m0), torch.from_numpy(m1), torch.from_numpy(m2)
    m0 = torch.bincount(cid, minlength=R).to(pts.dtype)
    m1 = torch.stack([torch.bincount(cid, weights=pts[i], minlength=R) for i in range(3)], -1)
    m2 = torch.zeros(R, 3, 3, dtype=pts.dtype, device=pts.device)
    for i in range(3):
        for j in range(i, 3):
            v = torch.bincount(cid, weights=pts[i] * pts[j], minlength=R)
            m2[:, i, j] = v
            m2[:, j, i] = v
    return m0, m1, m2


def quadric_test(cid: Tensor, pts: Tensor, R: int, pn: Tensor, pmu: Tensor, coef: bool = False):
    """Second-order surface test of point groups (principal curvatures, all groups at once).

    In the local frame of each group's plane (tangents ``e1, e2``, normal ``n``) the offsets
    ``w = (p - mu) . n`` are fitted by ``w = a u^2 + b uv + c v^2 + d u + e v + f`` (linear least
    squares from per-group moments). Args: ``cid (N,)`` group ids in ``[0,R)``, ``pts (3,N)``
    float64 metres, plane normals ``pn (R,3)`` and centroids ``pmu (R,3)``.

    Returns ``rss_plane (R,)``, ``rss_quad (R,)`` (m^2), principal curvatures ``k (R,2)`` (1/m,
    ``|k[:,0]| <= |k[:,1]|``) and the direction of the smaller curvature ``t (R,3)`` (the axis of a
    cylinder). With ``coef=True`` also ``(sol (R,6), e1 (R,3), e2 (R,3))``: the quadric's
    coefficients ``(a, b, c, d, e, f)`` and the tangent frame (see :func:`quadric_residual`)."""
    dt, dev = pts.dtype, pts.device
    from . import rings as _rk

    if (dev.type == "cpu" and dt == torch.float64 and R > 0 and _rk.available()
            and not (pts.requires_grad or pn.requires_grad or pmu.requires_grad)):  # the whole test compiled
        f = lambda t: np.ascontiguousarray(t.numpy(), np.float64)  # noqa: E731
        ww, rss_q, kk, t, sol, e1, e2 = (torch.from_numpy(x) for x in _rk._quadric_test_kernel(
            cid.contiguous().numpy(), f(pts), f(pn), f(pmu), int(R)))
        return (ww, rss_q, kk, t, (sol, e1, e2)) if coef else (ww, rss_q, kk, t)
    ex = torch.tensor([1.0, 0.0, 0.0], dtype=dt, device=dev).expand(R, 3)
    ey = torch.tensor([0.0, 1.0, 0.0], dtype=dt, device=dev).expand(R, 3)
    tmp = torch.where((pn[:, :1].abs() > 0.9), ey, ex)
    e1 = torch.linalg.cross(pn, tmp)
    e1 = e1 / e1.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    e2 = torch.linalg.cross(pn, e1)
    q = pts.T - pmu[cid]
    u = (q * e1[cid]).sum(-1)
    v = (q * e2[cid]).sum(-1)
    w = (q * pn[cid]).sum(-1)
    X = torch.stack([u * u, u * v, v * v, u, v, torch.ones_like(u)], -1)  # (N,6)
    A = torch.zeros(R, 36, dtype=dt, device=dev).index_add_(0, cid, (X[:, :, None] * X[:, None, :]).reshape(-1, 36)).view(R, 6, 6)
    bv = torch.zeros(R, 6, dtype=dt, device=dev).index_add_(0, cid, X * w[:, None])
    ww = torch.zeros(R, dtype=dt, device=dev).index_add_(0, cid, w * w)
    sc = torch.diagonal(A, dim1=-2, dim2=-1).clamp_min(1e-30).sqrt()  # column scaling (u^2 ~ 1e-3 m^2)
    As = A / (sc[:, :, None] * sc[:, None, :]) + 1e-9 * torch.eye(6, dtype=dt, device=dev)
    sol = torch.linalg.solve(As, (bv / sc)[..., None])[..., 0] / sc
    rss_q = (ww - (sol * bv).sum(-1)).clamp_min(0)
    Hs = torch.stack([torch.stack([2 * sol[:, 0], sol[:, 1]], -1), torch.stack([sol[:, 1], 2 * sol[:, 2]], -1)], -2)
    kk, vv = torch.linalg.eigh(Hs)
    order = kk.abs().argsort(-1)
    kk = torch.gather(kk, 1, order)
    v0 = torch.gather(vv, 2, order[:, None, :].expand(R, 2, 2))[:, :, 0]
    t = v0[:, :1] * e1 + v0[:, 1:] * e2
    if coef:
        return ww, rss_q, kk, t, (sol, e1, e2)
    return ww, rss_q, kk, t


def quadric_residual(pts: Tensor, sol: Tensor, e1: Tensor, e2: Tensor, n: Tensor, mu: Tensor) -> Tensor:
    """Height residuals ``|w - (a u^2 + b uv + c v^2 + d u + e v + f)|`` ``(N,)`` of points
    ``pts (N,3)`` to one quadric of :func:`quadric_test` (``sol (6,)``, tangents ``e1, e2``, plane
    normal ``n`` and centroid ``mu``, all ``(3,)``)."""
    from . import fits_jit as _fj

    if (pts.device.type == "cpu" and pts.dtype == torch.float64 and _fj.available()
            and not any(t.requires_grad for t in (pts, sol, e1, e2, n, mu))):  # one compiled pass, the same values
        f = lambda t: t.detach().to(torch.float64).numpy()  # noqa: E731
        return torch.from_numpy(_fj._quadric_residual_kernel(pts.numpy(), f(sol), f(e1), f(e2), f(n), f(mu)))
    q = pts - mu
    u, v, w = q @ e1, q @ e2, q @ n
    return (sol[0] * u * u + sol[1] * u * v + sol[2] * v * v + sol[3] * u + sol[4] * v + sol[5] - w).abs()


def _arc_span(pk: Tensor, a: Tensor, o: Tensor, trim: float) -> float:
    """``angular_coverage(pk, a, o, trim=trim)`` (radians) of ``pk (N,3)``; on the CPU without
    autograd in one compiled pass (:func:`.fits_jit._arc_span_kernel`, the same angles and
    quantiles to float rounding)."""
    from . import fits_jit as _fj

    if (pk.device.type == "cpu" and pk.dtype == torch.float64 and _fj.available() and 0.0 < trim < 0.5
            and not (pk.requires_grad or a.requires_grad or o.requires_grad)):
        return float(_fj._arc_span_kernel(pk.numpy(), a.detach().to(torch.float64).numpy(), o.detach().to(torch.float64).numpy(), float(trim)))
    from ..primitives.cylinder import angular_coverage

    return float(angular_coverage(pk, a, o, trim=trim))


def _bulges(pk: Tensor, a: Tensor, o: Tensor, r, s_med: float, prm) -> bool:
    """Is the cylinder ``(a, o, r)`` told from a plane on the points ``pk (N,3)``? Its visible arc
    (2-98 % of the points about the axis, at most a half turn) must bulge at least
    ``prm.cyl_sagitta`` noise bounds ``s_med`` (m) beyond its chord: the sagitta
    ``r (1 - cos(arc / 2))``. A flatter arc is a plane within the noise (a grazing crease of two
    planes, a large radius fitted to a nearly flat patch)."""
    if prm.cyl_sagitta <= 0:
        return True
    step = max(1, pk.shape[0] // _FIT_MAX)  # quantiles of a regular subsample
    arc = min(_arc_span(pk[::step], a, o, 0.02), math.pi)
    return float(r) * (1.0 - math.cos(arc / 2)) >= prm.cyl_sagitta * s_med


def sphere_fit(pts: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Algebraic least-squares sphere through ``pts (N,3)`` (``|p|^2 = 2 c.p + k``, on centred
    points). Returns ``center (3,)``, ``radius ()`` and the RMS of the radial residuals
    ``| |p - c| - R |`` (m). On the CPU (float64, no autograd) one compiled pass
    (:func:`.fits_jit._sphere_fit_kernel`, the normal equations: the same fit to float rounding)."""
    from . import fits_jit as _fj

    if pts.device.type == "cpu" and pts.dtype == torch.float64 and not pts.requires_grad and pts.shape[0] >= 4 and _fj.available():
        c, R, rms = _fj._sphere_fit_kernel(pts.contiguous().numpy())
        return torch.from_numpy(c), torch.tensor(R, dtype=torch.float64), torch.tensor(rms, dtype=torch.float64)
    c0 = pts.mean(0)
    q = pts - c0
    A = torch.cat([2.0 * q, torch.ones_like(q[:, :1])], 1)
    sol = torch.linalg.lstsq(A, (q * q).sum(1, keepdim=True)).solution[:, 0]
    c = sol[:3]
    R = (sol[3] + c @ c).clamp_min(0).sqrt()
    return c0 + c, R, ((q - c).norm(dim=1) - R).pow(2).mean().sqrt()


def _sphere_fits_better(pk: Tensor, c_rms: float, prm):
    """Does a sphere (:func:`sphere_fit`, one parameter fewer) explain the points ``pk (N,3)``
    clearly better than a cylinder of RMS ``c_rms`` (m): its RMS below ``curved_rms_ratio`` times
    the cylinder's (a ball far away, which a cylinder explains within the noise)? Returns the
    sphere ``(center, radius, rms)`` when it does, else ``None``. Measured on the synthetic presets,
    seeds 0-2 (scripts/diag_cylinder_tests.py): balls 0.45-0.68; the cylinder hypotheses on
    cylinders >= 1.17 but for three: two small ones on near cylinders (215 and 264 points, 0.79 and
    0.58) and a segment of 82 % can (0.74)."""
    sph = sphere_fit(pk)
    return sph if float(sph[2]) < prm.curved_rms_ratio * c_rms else None


def _profile_chi2(pk: Tensor, a: Tensor, o: Tensor, r, nbins: int = 8) -> float:
    """Lack of fit of a circular cross-section: the radial residuals of the points ``pk (N,3)`` to the
    cylinder ``(a, o, r)``, in ``nbins`` bins of equal count along the arc (angles about the axis),
    give ``chi^2 = sum_b n_b mean_b^2 / s^2`` with ``s`` the residuals' own standard deviation
    (``nbins`` degrees of freedom for a circle; a polygonal profile leaves a systematic pattern along
    the arc). ``0`` when a bin would hold fewer than 5 points."""
    from ..primitives.cylinder import arc_angles, cylinder_residuals

    if pk.shape[0] < 5 * nbins:
        return 0.0
    res = cylinder_residuals(pk, a, o, torch.as_tensor(r, dtype=pk.dtype, device=pk.device))  # signed
    parts = torch.tensor_split(res[torch.argsort(arc_angles(pk, a, o))], nbins)
    n_b = torch.tensor([float(p_.numel()) for p_ in parts], dtype=res.dtype, device=res.device)
    mb = torch.stack([p_.mean() for p_ in parts])
    sd = float(res.std())
    return float((mb * mb * n_b).sum()) / max(sd * sd, 1e-30)


#: :func:`_profile_chi2` above this = no circle. Measured (``scripts/diag_cylinder_tests.py``, the
#: hypotheses of ``curved_plane_segments``, synthetic seeds 0-2): cylinders 2-55 (the three above 26,
#: the 0.1 % tail of chi^2 with 8 degrees of freedom, are segments of 69-86 % can and other surfaces;
#: correlated noise and the fitted parameters widen the tail), box faces (square table legs, box
#: edges) 252-390
_PROFILE_CHI2 = 100.0


def _profile_fits(pk: Tensor, a: Tensor, o: Tensor, r) -> bool:
    """Is the cylinder's cross-section a circle (:func:`_profile_chi2` <= ``_PROFILE_CHI2``), not
    another convex profile (a square table leg seen edge-on, which a cylinder explains within the
    Kinect noise at 2 m)?"""
    return _profile_chi2(pk, a, o, r) <= _PROFILE_CHI2


def _fits_within_noise(res: Tensor, sig: Tensor, s_med: float, prm, n_min: int = 0) -> bool:
    """Does a curved model explain a component? Residuals ``res (N,)``: at least ``cyl_share`` of
    the points (and ``n_min``) within ``k_px sigma`` (``sig (N,)``), their RMS within ``k_rms s_med``."""
    from . import fits_jit as _fj

    if res.device.type == "cpu" and _fj.available() and not (res.requires_grad or sig.requires_grad):  # one compiled pass
        sg = sig.numpy()
        return bool(_fj._within_noise_kernel(res.numpy(), sg, sg.dtype.type(prm.k_px), float(prm.cyl_share), int(n_min),
                                             float(prm.k_rms * s_med)))
    ok = res <= prm.k_px * sig
    if int(ok.sum()) < max(n_min, int(prm.cyl_share * res.shape[0])):
        return False
    return float(res[ok].pow(2).mean().sqrt()) <= prm.k_rms * s_med


def _cylinder_explains(pk: Tensor, a: Tensor, o: Tensor, r: Tensor, sig: Tensor, s_med: float, prm, silhouette: bool = False) -> bool:
    """Does the cylinder ``(a, o, r)`` explain the component ``pk (N,3)``? Plausible radius, at least
    ``prm.cyl_share`` of the points within ``k_px sigma`` (``sig (N,)``) with an inlier RMS within
    ``k_rms`` noise, and seen from outside (``prm.cyl_convex`` of the radial directions face the camera).
    With ``silhouette=True`` a radial direction up to ``asin(s_med / r)`` behind the silhouette counts
    as facing (the angle a noise bound turns it there), and the share needed is at most
    ``prm.cyl_share``: a whole plane segment retested as a cylinder may hold a rim of the surface
    around it, as much as the fit may leave."""
    return _cylinder_explains_rms(pk, a, o, r, sig, s_med, prm, silhouette)[0]


def _cylinder_explains_rms(pk: Tensor, a: Tensor, o: Tensor, r: Tensor, sig: Tensor, s_med: float, prm,
                           silhouette: bool = False) -> tuple[bool, float | None]:
    """:func:`_cylinder_explains` and the RMS of the distances of all of ``pk`` to the cylinder. On
    the CPU without autograd in one compiled pass (:func:`.fits_jit._cylinder_explains_kernel`, the
    same tests to float rounding) that gives the RMS too; ``None`` for it where the radius test fails
    and from the tensor path (the caller computes it where it needs it)."""
    if not (_CYL_R_MIN < float(r) < _CYL_R_MAX):
        return False, None
    from . import fits_jit as _fj

    if pk.device.type == "cpu" and _fj.available() and not (pk.requires_grad or a.requires_grad or o.requires_grad or r.requires_grad):
        sg = sig.detach().numpy()
        tol = min(0.5, s_med / max(float(r), 1e-9)) if silhouette else 0.0
        need = min(prm.cyl_convex, prm.cyl_share) if silhouette else prm.cyl_convex
        ok, rms = _fj._cylinder_explains_kernel(pk.detach().numpy(), a.detach().numpy(), o.detach().numpy(), float(r), sg,
                                                sg.dtype.type(prm.k_px), float(prm.cyl_share), int(prm.s_min),
                                                float(prm.k_rms * s_med), bool(silhouette), float(tol), float(need))
        return bool(ok), float(rms)
    res = _cyl_residual(pk, a, o, r)
    if not _fits_within_noise(res, sig, s_med, prm, prm.s_min):
        return False, None
    q = pk - o
    w = q - (q @ a)[:, None] * a
    if silhouette:
        tol = min(0.5, s_med / max(float(r), 1e-9))
        cosv = (w * pk).sum(-1) / (w.norm(dim=-1) * pk.norm(dim=-1)).clamp_min(1e-12)
        return float((cosv < tol).to(torch.float64).mean()) >= min(prm.cyl_convex, prm.cyl_share), None
    return float(((w * pk).sum(-1) < 0).to(torch.float64).mean()) >= prm.cyl_convex, None


def _planes_explain_better(idx: Tensor, residual, Pf: Tensor, sigf: Tensor,
                           H: int, W: int, prm, generator: torch.Generator, max_planes: int = 2, half: dict | None = None) -> bool:
    """Is the component ``idx`` a crease of a few planes rather than the curved model whose point
    residuals ``residual(pts (M,3)) -> (M,)`` are given (a cylinder, a quadric)? True when at most
    ``max_planes`` RANSAC planes (:func:`ransac_planes`) cover ``cyl_share`` of it with a smaller
    residual sum of squares than the model's on the same pixels (the simpler, piecewise-planar
    explanation wins when it fits better). Runs on every 2nd row and column of the component (a 2x
    coarser grid keeps its 4-connectivity). ``half``: a dict that keeps that grid's points and
    noise bounds for the next call on the same ``Pf``/``sigf`` (the caller's per-frame cache)."""
    rows, cols = idx // W, idx % W
    ev = (rows % 2 == 0) & (cols % 2 == 0)
    H2, W2 = (H + 1) // 2, (W + 1) // 2
    ids = (rows[ev] // 2) * W2 + cols[ev] // 2
    if ids.numel() < 8:
        return False
    if half is not None and "P2" in half:
        P2, s2 = half["P2"], half["s2"]
    else:
        P2 = Pf.reshape(3, H, W)[:, ::2, ::2].reshape(3, -1)
        s2 = sigf.reshape(H, W)[::2, ::2].reshape(-1)
        if half is not None:
            half["P2"], half["s2"] = P2, s2
    sub = dataclasses.replace(prm, s_min_plane=max(3, prm.s_min_plane // 4))
    # the planes must cover cyl_share of it, or all of it but a remainder too small for a plane
    # segment of its own (a box face with a sliver of its grazing top: no second plane to find)
    need = max(1, min(int(math.ceil(prm.cyl_share * ids.numel())), ids.numel() - sub.s_min_plane + 1))
    pl = ransac_planes(ids, P2, s2, H2, W2, sub, generator, None, n_hyp=64, n_score=512, max_planes=max_planes, need=need)
    if not pl:
        return False
    n_cov = sum(int(q.numel()) for q, _ in pl)
    if n_cov < need:
        return False
    rss_p = sum(float((q.numel()) * m[2] ** 2) for q, m in pl)
    pts = torch.cat([P2[:, q].T for q, _ in pl]).to(torch.float64)
    rss_c = float(residual(pts).pow(2).sum())
    return rss_p < rss_c


# Pre-test of the cylinder fits of the curved stage: a component whose best quadric (second-order
# height field, already fitted for all components) leaves an RMS above this many noise bounds is
# not fitted (measured: every cylinder that _cylinder_explains accepted on the ABW, TUM and
# scene-check frames had a quadric RMS <= 2.3 noise bounds; 4 rejects ~30 % of the failing fits)
_CYL_PRE_RMS = 4.0
#: ... and (curved_plane_segments) a plane segment whose quadric leaves more than this share of the
#: plane's residual sum of squares (RMS ratio 0.9) is not fitted
_QUAD_PRE_RSS = 0.81


def _doubly_curved(k: int, idx: Tensor, pk: Tensor, q_coef, k_q: Tensor, t_q: Tensor, pn: Tensor, pmu: Tensor,
                   sigf: Tensor, s_med: float, Pf: Tensor, H: int, W: int, prm, half: dict | None = None) -> bool:
    """Is component ``k`` (pixels ``idx``, points ``pk (N,3)``) one doubly curved surface? Its
    quadric (:func:`quadric_test`) explains it as a cylinder must (``cyl_share`` of the points
    within ``k_px`` noise, inlier RMS within ``k_rms`` noise), its smaller principal curvature
    bends it by more than ``k_px`` noise over its extent along that direction (sag
    ``|k_min| L^2 / 8``; a cylinder or a plane does not), and at most 3 RANSAC planes do not
    explain it better (a polyhedral corner or crease is planes)."""
    sol, e1, e2 = q_coef
    if not _fits_within_noise(quadric_residual(pk, sol[k], e1[k], e2[k], pn[k], pmu[k]), sigf[idx], s_med, prm):
        return False
    t = t_q[k] / t_q[k].norm().clamp_min(1e-12)
    ext = (pk - pmu[k]) @ t
    sag = float(k_q[k, 0].abs()) * float(ext.max() - ext.min()) ** 2 / 8.0
    if sag < prm.k_px * s_med:
        return False
    gen = torch.Generator().manual_seed(int(prm.seed) + 15485863 + int(k))  # its own draws: other fits unchanged
    return not _planes_explain_better(idx, lambda q: quadric_residual(q, sol[k], e1[k], e2[k], pn[k], pmu[k]),
                                      Pf, sigf, H, W, prm, gen, max_planes=3, half=half)


def _skip_cylinder_fit(n: int, gen: torch.Generator) -> None:
    """Advance ``gen`` exactly as :func:`fit_cylinder` on ``n`` points would (the random draws of
    its RANSAC circle), so that the fits after a skipped one see the same random numbers."""
    st = -(-n // _FIT_MAX)
    nxy = len(range(0, n, st))
    torch.randint(0, nxy, (32, 3), generator=gen)
    if nxy > 384:
        torch.randint(0, nxy, (384,), generator=gen)


def _cyl_residual(pts: Tensor, a: Tensor, o: Tensor, r: Tensor) -> Tensor:
    q = pts - o
    al = q @ a
    w = q - al[:, None] * a
    return ((w * w) @ torch.ones(3, dtype=w.dtype, device=w.device)).sqrt().sub(r).abs()


def _points_median(Pf: Tensor, sigf: Tensor, idx: Tensor) -> tuple[Tensor, float]:
    """``(Pf[:, idx].T (n,3) float64, float(sigf[idx].median()))``: a component's points and its
    median noise bound (``Pf (3,N)``, ``sigf (N,)`` float64, ``idx (n,)`` non-empty). One compiled
    call on the CPU (:func:`.rings._points_median_kernel`; the same values and memory layout)."""
    from . import rings as _rk

    if idx.device.type == "cpu" and _rk.available() and not Pf.requires_grad:
        pk, med = _rk._points_median_kernel(Pf.numpy(), sigf.numpy(), idx.numpy())
        return torch.from_numpy(pk).T, float(med)
    return Pf.index_select(1, idx).T.to(torch.float64), float(sigf[idx].median())


def _free_components(L: Tensor, P: Tensor, V: Tensor, sig: Tensor, jump: Tensor, prm, pix: np.ndarray | None = None):
    """Connected components (4-neighbourhood) of the unlabelled valid pixels of ``L (H,W)``, cut at
    depth jumps. Returns ``None`` when none has ``s_min_plane`` pixels, else ``(free mask,
    comp (H,W) int32 labels 1.., stats, areas (R,), big (R,), sel (M,) flat pixels of the big
    components, cid (M,) their component, pts (3,M) float64, sigf (H*W,) float64 noise bound at
    sel, moments m0, m1, m2)``. On the CPU with numba in one compiled pass over the valid pixels
    (:func:`.rings._free_components_kernel`: OpenCV's components and numbering; the background row
    of ``stats`` is not filled), else by OpenCV and tensor code. ``pix``: the flat indices of the
    valid pixels of ``V``, ascending, when the caller has them (the compiled pass then does not
    search ``V`` for them)."""
    import cv2

    H, W = L.shape
    dev = L.device
    z = P[2]
    free = V & (L < 0)
    from . import rings as _rk

    if dev.type == "cpu" and _rk.available():
        ncomp, comp, stats, sel, cid, pts, sigf = _rk._free_components_kernel(
            np.flatnonzero(V.contiguous().numpy()) if pix is None else pix, z.contiguous().reshape(-1).numpy(), jump.to(z.dtype).contiguous().reshape(-1).numpy(),
            L.contiguous().reshape(-1).numpy(), int(H), int(W), P.reshape(3, -1).contiguous().numpy(),
            sig.contiguous().reshape(-1).numpy(), int(prm.s_min_plane))
        if ncomp <= 1 or sel.size == 0:
            return None
        areas_np = stats[1:, cv2.CC_STAT_AREA].astype(np.int64)
        sel, cid, pts, sigf = (torch.from_numpy(x) for x in (sel, cid, pts, sigf))
        m0, m1, m2 = _bin_moments(cid, pts, ncomp - 1)
        return (free, comp.reshape(H, W), stats, torch.from_numpy(areas_np), torch.from_numpy(areas_np >= prm.s_min_plane),
                sel, cid, pts, sigf, m0, m1, m2)
    jh = (z[:, 1:] - z[:, :-1]).abs() > jump[:, 1:]
    jv = (z[1:, :] - z[:-1, :]).abs() > jump[1:, :]
    cut = torch.zeros(H, W, dtype=torch.bool, device=dev)
    cut[:, 1:] |= jh
    cut[:, :-1] |= jh
    cut[1:, :] |= jv
    cut[:-1, :] |= jv
    Mn = (free & ~cut).cpu().contiguous().view(torch.uint8).numpy()
    ncomp, comp, stats, _ = cv2.connectedComponentsWithStats(Mn, connectivity=4)
    if ncomp <= 1:
        return None
    areas_np = stats[1:, cv2.CC_STAT_AREA].astype(np.int64)
    big_np = areas_np >= prm.s_min_plane
    if not big_np.any():
        return None
    compf = comp.reshape(-1)
    sel_np = np.flatnonzero(np.take(np.concatenate([[False], big_np]), compf))
    sel = torch.from_numpy(sel_np).to(dev)
    cid = torch.from_numpy(compf[sel_np].astype(np.int64) - 1).to(dev)
    # only the free pixels go to float64 (moments need it); the full image stays in its dtype
    pts = P.reshape(3, -1)[:, sel].to(torch.float64)
    sigf = torch.zeros(H * W, dtype=torch.float64, device=dev)
    sigf[sel] = sig.reshape(-1)[sel].to(torch.float64)
    m0, m1, m2 = _bin_moments(cid, pts, ncomp - 1)
    return (free, comp, stats, torch.from_numpy(areas_np).to(dev), torch.from_numpy(big_np).to(dev), sel, cid, pts, sigf,
            m0, m1, m2)


def _add_component_planes(Lf: Tensor, models, planar: Tensor, sel: Tensor, cid: Tensor, pts: Tensor, sigf: Tensor,
                          pn, pd, pmu, rms, m0, m1, m2, prm) -> None:
    """The ``planar (R,)`` components become plane models (added to ``models``); their pixels within
    ``k_px`` noise (or the RMS) of the plane take the new labels in ``Lf (H*W,)`` (in place)."""
    from .grg import PLANE

    dev = Lf.device
    from . import rings as _rk

    if dev.type == "cpu" and _rk.available() and pts.dtype == torch.float64 and pn.dtype == torch.float64:
        inl = _rk.component_inliers_numba(cid, pts, sel, sigf, pn, pd, planar, rms, prm.k_px)  # one compiled pass
    else:
        res = pn[:, 0][cid] * pts[0] + pn[:, 1][cid] * pts[1] + pn[:, 2][cid] * pts[2] + pd[cid]
        inl = planar[cid] & (res.abs() <= prm.k_px * torch.maximum(sigf[sel], rms[cid]))
    pidx = torch.nonzero(planar).squeeze(1)
    if pidx.numel() == 0:
        return
    R = planar.numel()
    newid = torch.full((R,), -1, dtype=torch.long, device=dev)
    newid[pidx] = models.add_rows(PLANE, pn[pidx], pd[pidx], pmu[pidx], torch.zeros(pidx.numel(), dtype=torch.float64, device=dev),
                                  m0[pidx], m1[pidx], m2[pidx], rms[pidx])
    Lf[sel[inl]] = newid[cid[inl]]


def leftover_planes(L: Tensor, P: Tensor, V: Tensor, models, noise, sig: Tensor, jump: Tensor, prm) -> Tensor:
    """The planes-only counterpart of :func:`leftovers`: of the connected components of unlabelled
    pixels (cut at depth jumps), those that are one plane within the noise become plane segments;
    the rest stays unlabelled. Same arguments; returns the updated labels ``(H,W)``."""
    from .grg import plane_from_moments
    from .cells import cos_incidence

    fc = _free_components(L, P, V, sig, jump, prm)
    if fc is None:
        return L
    _, _, _, _, big, sel, cid, pts, sigf, m0, m1, m2 = fc
    pn, pd, pmu, lam = plane_from_moments(m0, m1, m2)
    rms = lam[:, 0].sqrt()
    planar = big & (rms <= prm.k_rms * noise(pmu[:, 2]) * cos_incidence(pn, pmu))
    Lf = L.reshape(-1).clone()
    _add_component_planes(Lf, models, planar, sel, cid, pts, sigf, pn, pd, pmu, rms, m0, m1, m2, prm)
    return Lf.view(L.shape)


def leftovers(L: Tensor, P: Tensor, V: Tensor, models, noise, sig: Tensor, jump: Tensor, prm, b: int, depth: int = 0,
              budget: list | None = None, half: dict | None = None, pix: np.ndarray | None = None) -> Tensor:
    """Curved-surface stage on one frame: connected components of unlabelled pixels (cut at depth
    jumps) become small planes, cylinders or "other" segments (added to ``models``).

    Args:
        L: ``(H,W)`` labels; P: ``(3,H,W)`` points; V: ``(H,W)`` valid; noise: :class:`.cells.NoiseModel`;
        sig, jump: ``(H,W)`` noise bound and depth-jump threshold (m). ``depth``, ``budget``, ``half``,
        ``pix``: the second pass's level, the frame's RANSAC budget and coarse grid, and the valid
        pixels of ``V`` (internal; the second pass updates the first pass's private copy of the
        labels in place). Returns the updated labels.
    """
    from .grg import PLANE, CYL, OTHER, plane_from_moments

    H, W = L.shape
    dev = L.device
    fc = _free_components(L, P, V, sig, jump, prm, pix=pix)
    if fc is None:
        return L
    # all components at once: moments by bincount, plane fits by batched PCA
    free, comp, stats, areas, big, sel, cid, pts, sigf, m0, m1, m2 = fc
    comp_t = torch.from_numpy(comp).to(dev).view(-1)
    Lf = L.reshape(-1).clone() if depth == 0 else L.reshape(-1)  # (the second pass: the first pass's own copy)
    R = int(areas.numel())
    Pf = P.reshape(3, -1)

    from . import rings as _rk

    if dev.type == "cpu" and _rk.available():  # the big components' pixels grouped by component, one compiled pass
        order, offs, _ = _rk.label_index_numba(cid.numpy() + 1, R, max(1, cid.numel()))
        sel_g = sel.numpy()[order]

        def _pixels_of(k: int) -> Tensor:
            """flat pixel indices (ascending) of component ``k`` (= ``sel[cid == k]``)"""
            return torch.from_numpy(sel_g[offs[k]:offs[k + 1]])
    else:
        def _pixels_of(k: int) -> Tensor:
            """flat pixel indices (ascending) of component ``k`` (= ``sel[cid == k]``), from its bounding box"""
            x, y, w, h = (int(v) for v in stats[k + 1, :4])
            rr, cc = np.nonzero(comp[y:y + h, x:x + w] == k + 1)
            return torch.from_numpy((rr + y) * W + (cc + x)).to(dev)
    pn, pd, pmu, lam = plane_from_moments(m0, m1, m2)
    rms = lam[:, 0].sqrt()
    from .cells import cos_incidence

    s_c = noise(pmu[:, 2]) * cos_incidence(pn, pmu)
    planar = big & (rms <= prm.k_rms * s_c)
    cache = {}  # component -> (normals, cylinder fit, its RMS) of the flat-but-curved pre-check
    curved = torch.zeros(R, dtype=torch.bool, device=dev)
    if prm.classify:
        # second-order test on the points (principal curvatures): a component is curved when a
        # quadric explains it clearly (RMS <= 0.8x the plane's) and significantly (BIC, 3 more
        # parameters) better than its plane. Noise-robust where difference normals are not (thin,
        # far cylinders at Kinect noise), and it gives the cylinder axis (zero-curvature direction).
        st_q = max(1, cid.numel() // 16384)  # a regular pixel subsample is enough for the test
        rss_p, rss_q, k_q, t_q, q_coef = quadric_test(cid[::st_q], pts[:, ::st_q], R, pn, pmu, coef=True)
        # the quadric's RMS (m) per component: a cheap pre-test of the cylinder fits below
        rms_q = (rss_q / torch.bincount(cid[::st_q], minlength=R).clamp_min(1)).sqrt()
        nq = (m0 / st_q).clamp_min(7)
        curved = big & (areas >= prm.s_min) & (rss_q < 0.64 * rss_p) & (nq * torch.log(rss_p.clamp_min(1e-30) / rss_q.clamp_min(1e-30)) > 3 * torch.log(nq))
        # a component flat within the noise can still be a small cylinder: if a cylinder explains it
        # clearly better than the plane (RMS <= 0.8x), it is curved
        chk = torch.nonzero(planar & curved).squeeze(1).tolist()[:16]
        g0 = torch.Generator().manual_seed(int(prm.seed) + 7919)
        for k in chk:
            idx = _pixels_of(k)
            pk, s_k = _points_median(Pf, sigf, idx)
            a, o, r, _ = fit_cylinder(pk, None, 2.0 * s_k, generator=g0, axis=t_q[k], inliers=False)
            ok_e, crms = _cylinder_explains_rms(pk, a, o, r, sigf[idx], s_k, prm)
            if crms is None:
                crms = float(_cyl_residual(pk, a, o, r).pow(2).mean().sqrt())
            if float(r) < 1.0 and crms < prm.curved_rms_ratio * float(rms[k]) and ok_e:
                planar[k] = False
                cache[k] = (None, (a, o, r), crms)  # explained, with this RMS (not tested again below)
    # planes: accept pixels within k_px sigma of their component plane
    _add_component_planes(Lf, models, planar, sel, cid, pts, sigf, pn, pd, pmu, rms, m0, m1, m2, prm)
    # curved candidates: the few large non-planar components, one by one
    cand = torch.nonzero(big & ~planar & (areas >= prm.s_min)).squeeze(1)
    if cand.numel() == 0:
        return Lf.view(H, W)
    cand = cand[torch.argsort(-areas[cand])][:64 if depth == 0 else 16]
    gen = torch.Generator().manual_seed(int(prm.seed))
    gen_r = torch.Generator().manual_seed(int(prm.seed) + 104729)
    if budget is None:
        budget = [_RANSAC_PLANES]  # RANSAC planes per frame, shared with the second pass (a bound on the time)
    rest = []
    split = []  # (component, pixels) for the half-block re-split
    # the 2x coarser grid of _planes_explain_better, built once per frame: the second pass's
    # pixels are pixels of this pass's big components, whose noise bounds it holds already
    half = {} if half is None else half
    zero = torch.zeros((), dtype=torch.float64, device=dev)
    from .grg import scaled_cell

    c_now = scaled_cell(prm.cell, H, W)
    for k in cand.tolist():
        idx = _pixels_of(k)
        if prm.classify:  # (the points and the noise level only for the curved-surface tests)
            pk, s_med = _points_median(Pf, sigf, idx)
            nn, fit, c_rms = cache.get(k, (None, None, None))
            cls = 5
            if fit is not None:
                cls = 1
            elif bool(curved[k]):  # curved by the quadric test: axis from the curvatures
                cls = 1
                if float(rms_q[k]) > _CYL_PRE_RMS * s_med:
                    _skip_cylinder_fit(pk.shape[0], gen)
                    cls = 5
                else:
                    fit = fit_cylinder(pk, None, 2.0 * s_med, generator=gen, axis=t_q[k], inliers=False)[:3]
            else:
                nn = _component_normals(Pf, comp_t, idx, H, W).to(torch.float64)
                if nn.shape[0] >= 20:
                    cls = classify_normals(nn, prm.plane_ratio, prm.cyl_ratio)[0]
                if cls == 1 and float(rms_q[k]) > _CYL_PRE_RMS * s_med:
                    _skip_cylinder_fit(pk.shape[0], gen)
                    cls = 5
            if cls == 1:
                a, o, r = fit if fit is not None else fit_cylinder(pk, nn, 2.0 * s_med, generator=gen, inliers=False)[:3]
                # a cylinder that leaves more than 3/4 of the noise may be a crease of planes: the
                # piecewise-planar alternative is tried then (a crease fitted by a cylinder always
                # leaves its curvature mismatch on top of the noise)
                # ... and a ball that a cylinder explains within the noise (far away, at Kinect
                # noise) is fitted clearly better by a sphere
                ok, e_rms = (True, c_rms) if c_rms is not None else _cylinder_explains_rms(pk, a, o, r, sigf[idx], s_med, prm)
                if ok:
                    crms = e_rms if e_rms is not None else float(_cyl_residual(pk, a, o, r).pow(2).mean().sqrt())
                    ok = not (crms > 0.75 * s_med and _planes_explain_better(
                        idx, lambda q, a=a, o=o, r=r: _cyl_residual(q, a, o, r), Pf, sigf, H, W, prm, gen_r, half=half)
                    ) and _sphere_fits_better(pk, crms, prm) is None
                if ok:
                    # absorb free pixels (incl. those next to depth jumps) around the component
                    rows, cols = idx // W, idx % W
                    r0, r1 = int(rows.min()) - 3, int(rows.max()) + 4
                    c0, c1 = int(cols.min()) - 3, int(cols.max()) + 4
                    r0, c0, r1, c1 = max(r0, 0), max(c0, 0), min(r1, H), min(c1, W)
                    sub = torch.nonzero(free[r0:r1, c0:c1])
                    bidx = (sub[:, 0] + r0) * W + sub[:, 1] + c0
                    bp = Pf.index_select(1, bidx).T.to(torch.float64)
                    bres = _cyl_residual(bp, a, o, r)
                    bidx = bidx[bres <= prm.k_px * sig.reshape(-1)[bidx].to(torch.float64)]
                    bidx = bidx[Lf[bidx] < 0]
                    allp = Pf.index_select(1, bidx).T.to(torch.float64)
                    a2, o2, r2 = refine_cylinder(allp, a, o, r)
                    # the refit over all its pixels can leave the plausible radii (a nearly flat patch:
                    # the radius runs off to tens of metres): then there is no evidence of a cylinder,
                    # and the component goes on as a non-cylinder (re-split into planes below)
                    if _CYL_R_MIN < float(r2) < _CYL_R_MAX and _bulges(allp, a2, o2, r2, s_med, prm):
                        sid = models.add(CYL, a2, zero, o2, r2, *_moments(allp), s=_cyl_residual(allp, a2, o2, r2).pow(2).mean().sqrt())
                        Lf[bidx] = sid
                        continue
            # doubly curved (a ball, a bowl, a rounded object): "other" as one segment, not cut
            # into planar patches by the re-split below
            if bool(curved[k]) and _doubly_curved(k, idx, pk, q_coef, k_q, t_q, pn, pmu, sigf, s_med, Pf, H, W, prm, half=half):
                sid = models.add(OTHER, torch.zeros(3, dtype=torch.float64, device=dev), zero, pmu[k], zero, m0[k], m1[k], m2[k])
                Lf[idx] = sid
                continue
        # not one plane, not a cylinder: split with the plane stage at half the block size (below,
        # all such components of the frame in one pass)
        if c_now >= 4 and depth < 1 and prm.resplit:
            split.append((k, idx))
            continue
        sid = models.add(OTHER, torch.zeros(3, dtype=torch.float64, device=dev), zero, pmu[k], zero, m0[k], m1[k], m2[k])
        Lf[idx] = sid
    if split:
        from .grg import plane_stage

        # one plane stage at half the block size for all of them: each component's bounding box is a
        # tile of a mosaic, aligned to the block grid and one empty block apart (no block, seed,
        # growth or border decision crosses tiles; the noise estimate is the tiles' joint one)
        c2 = max(2, c_now // 2)
        boxes = []
        for _, q in split:
            rr_, cc_ = q // W, q % W
            boxes.append((int(rr_.min()), int(rr_.max()) + 1, int(cc_.min()), int(cc_.max()) + 1))
        Wm = max(W, max(-(-(b1 - b0) // c2) * c2 + c2 for _, _, b0, b1 in boxes))
        # shelf packing, tallest tiles first
        tsz = [(-(-(a1 - a0) // c2) * c2 + c2, -(-(b1 - b0) // c2) * c2 + c2) for a0, a1, b0, b1 in boxes]
        place, x, y, shelf = [None] * len(boxes), 0, 0, 0
        for i in sorted(range(len(boxes)), key=lambda j: -tsz[j][0]):
            th, tw = tsz[i]
            if x + tw > Wm:
                x, y, shelf = 0, y + shelf, 0
            place[i] = (y, x)
            x, shelf = x + tw, max(shelf, th)
        Hm = y + shelf
        # every tile's pixels at once: their mosaic positions (flat), then one scatter of points and validity
        qs = torch.cat([q for _, q in split])
        ln = [int(q.numel()) for _, q in split]
        shift = torch.tensor([(ty - a0) * Wm + (tx - b0) for (a0, _, b0, _), (ty, tx) in zip(boxes, place)], dtype=qs.dtype, device=dev)
        mpos = (qs // W) * Wm + qs % W + torch.repeat_interleave(shift, torch.tensor(ln, device=dev))
        Vc = torch.zeros(Hm * Wm, dtype=torch.bool, device=dev)
        Pc = torch.zeros(3, Hm * Wm, dtype=P.dtype, device=dev)
        Vc[mpos] = True
        Pc.index_copy_(1, mpos, Pf.index_select(1, qs))
        Vc, Pc = Vc.view(Hm, Wm), Pc.view(3, Hm, Wm)
        tile_pix = torch.split(mpos, ln)  # each tile's flat mosaic positions
        sub = dataclasses.replace(prm, cell=c2, compile=False)  # mosaic sizes vary: never compile per size
        Lc, mc, _, _, _ = plane_stage(Pc, Vc, sub, c2, noise=None)
        off = models.extend(mc) if len(mc) else 0
        Lcf = Lc.reshape(-1)
        for (k, idx), tp in zip(split, tile_pix):
            got_any = False
            if len(mc):
                lab = Lcf[tp]
                got = lab >= 0
                got_any = bool(got.any())
                Lf[idx[got]] = lab[got] + off
                idx = idx[~got]
            # what the block stage left: planes by seeded sequential RANSAC (largest connected inlier set)
            if prm.s_min_plane <= idx.numel() <= _RANSAC_MAX_PX and budget[0] > 0:
                for pidx_, pl, (c0_, c1_, c2_, cen_) in ransac_planes(idx, Pf, sigf, H, W, prm, gen_r, budget, moments=True):
                    sid = models.add(PLANE, pl[0], pl[1], cen_, zero, c0_, c1_, c2_, s=pl[2])
                    Lf[pidx_] = sid
                idx = idx[Lf[idx] < 0]
            if got_any or idx.numel() < m0[k]:
                if idx.numel() < prm.s_min:
                    continue
                if depth < 1 and idx.numel() <= _RANSAC_MAX_PX:  # the rest once more through this stage (its pieces may be cylinders now)
                    rest.append(idx)
                    continue
                pk = Pf.index_select(1, idx).T.to(torch.float64)
                m0k, m1k, m2k = _moments(pk)
                sid = models.add(OTHER, torch.zeros(3, dtype=torch.float64, device=dev), zero, pk.mean(0), zero, m0k, m1k, m2k)
                Lf[idx] = sid
                continue
            sid = models.add(OTHER, torch.zeros(3, dtype=torch.float64, device=dev), zero, pmu[k], zero, m0[k], m1[k], m2[k])
            Lf[idx] = sid
    if rest:
        allr = torch.cat(rest)
        Vr = torch.zeros(H * W, dtype=torch.bool, device=dev)
        Vr[allr] = True
        return leftovers(Lf.view(H, W), P, Vr.view(H, W), models, noise, sig, jump, prm, b, depth=depth + 1, budget=budget, half=half,
                         pix=np.unique(allr.numpy()) if dev.type == "cpu" else None)
    return Lf.view(H, W)


def ransac_planes(idx: Tensor, Pf: Tensor, sigf: Tensor, H: int, W: int, prm, generator: torch.Generator,
                  budget: list | None = None, n_hyp: int = 128, n_score: int = 1024, max_planes: int = 8,
                  need: int = 0, moments: bool = False):
    """Sequential RANSAC planes in a complex component (what the block stages could not split).

    ``idx (N,)`` flat pixel indices, ``Pf (3,H*W)`` points, ``sigf (H*W,)`` float64 noise bound.
    Repeatedly: ``n_hyp`` seeded 3-point hypotheses scored on a regular subsample; the best one's
    inliers (``|n.p + d| <= k_px sigma cos``) are cut to their largest 4-connected set (OpenCV),
    the plane is refitted (PCA; errors-in-variables, :func:`.grg.plane_from_moments` with ``eiv``,
    when its narrow in-plane variance is below ``eiv_var`` squared noise bounds) and the set
    recollected; kept while it has ``s_min_plane`` pixels
    and an RMS within ``k_rms`` noise. Returns a list of ``(pixels (M,), (n (3,), d (), rms ()))``
    (float64, detached); ``budget[0]`` (planes left for the frame) is decremented. ``need``: stop
    early when the planes still allowed cannot cover ``need`` pixels in all (each no larger than the
    last one found). ``moments``: every item also carries the moment sums of its pixels' points
    (float64), ``(count (), sum (3,), raw second moments (3,3), centroid (3,))``, from the last refit."""
    import cv2
    from . import fits_jit
    from .cells import cos_incidence, flat_nonzero
    from .grg import plane_from_moments

    if idx.device.type == "cpu" and fits_jit.available():
        return _ransac_planes_np(idx, Pf, sigf, W, prm, generator, budget, n_hyp, n_score, max_planes, need, moments)
    out = []
    rem = idx
    # the remaining pixels' points, noise bounds and inverse ranges, filtered as planes are taken
    P3 = Pf.index_select(1, rem)
    tol_r = prm.k_px * sigf[rem]
    inv_rr = (P3.T * P3.T).sum(1).rsqrt()
    while rem.numel() >= prm.s_min_plane and len(out) < max_planes and (budget is None or budget[0] > 0):
        N = rem.numel()
        tol0 = tol_r
        st = max(1, N // n_score)
        ps, ts = Pf[:, rem[::st]].T.to(torch.float64), tol0[::st]
        tri = torch.randint(0, N, (n_hyp, 3), generator=generator).to(rem.device)
        pt = Pf[:, rem[tri.reshape(-1)]].T.to(torch.float64).view(n_hyp, 3, 3)
        a, b, c = pt[:, 0], pt[:, 1], pt[:, 2]
        nh = torch.linalg.cross(b - a, c - a)
        nn = nh.norm(dim=1)
        good = nn > 1e-9
        nh = nh / nn.clamp_min(1e-30)[:, None]
        dh = -(nh * a).sum(1)
        # scored in the points' dtype, the incidence cosine per hypothesis at the mean viewing ray
        ray = ps.mean(0)
        ci = ((nh @ ray).abs() / ray.norm().clamp_min(1e-12)).clamp_min(0.2)
        dt = Pf.dtype
        dot = ps.to(dt) @ nh.T.to(dt)  # (n, h)
        score = torch.le(dot.add_(dh.to(dt)).abs_(), ts.to(dt)[:, None] * ci.to(dt)[None, :]).sum(0)  # in place: 2 fewer (n, h) buffers
        score = torch.where(good, score, torch.full_like(score, -1))
        h = int(score.argmax())
        if int(score[h]) * st < prm.s_min_plane:
            break
        n_, d_ = nh[h], dh[h]
        comp_sel = None
        pd_ = P3.T  # the points' dtype for the inlier tests
        inv_r = inv_rr
        for _ in range(2):  # inliers -> largest connected set -> refit
            nd, dd = n_.to(pd_.dtype), d_.to(pd_.dtype)
            dot = pd_ @ nd
            inl = (dot + dd).abs() <= tol0.to(pd_.dtype) * (dot.abs() * inv_r).clamp_min(0.2)
            pos = flat_nonzero(inl)
            ii = rem[pos]
            if ii.numel() < prm.s_min_plane:
                comp_sel = None
                break
            rr, cc = np.divmod(ii.cpu().numpy(), W)  # the inlier mask in its bounding box (NumPy / OpenCV)
            rr, cc = rr - rr.min(), cc - cc.min()
            m = np.zeros((int(rr.max()) + 1, int(cc.max()) + 1), np.uint8)
            m[rr, cc] = 1
            nc, lab = cv2.connectedComponents(m, connectivity=4)
            lab_p = lab[rr, cc]
            big = int(np.bincount(lab_p, minlength=nc)[1:].argmax()) + 1
            in_big = torch.from_numpy(lab_p == big).to(rem.device)
            comp_sel, pos_sel = ii[in_big], pos[in_big]
            q = Pf.index_select(1, comp_sel).T.to(torch.float64)
            n0 = torch.tensor(float(q.shape[0]), dtype=torch.float64, device=q.device)
            mom = (n0[None], q.sum(0)[None], (q.T @ q)[None])
            n_, d_, mu, lam = plane_from_moments(*mom)
            # a RANSAC plane is often a narrow face of a complex component (a shelf front, a leg):
            # when its narrow in-plane variance is below eiv_var noise variances, the depth noise
            # tilts its PCA normal and the errors-in-variables one is used
            if float(lam[0, 1]) < prm.eiv_var * float(sigf[comp_sel].median()) ** 2:
                n_, d_, mu, lam = plane_from_moments(*mom, eiv=True)
            n_, d_, rms = n_[0], d_[0], lam[0, 0].sqrt()
        if comp_sel is None or comp_sel.numel() < prm.s_min_plane:
            break
        s_med = float(sigf[comp_sel].median() * cos_incidence(n_, mu[0]))
        if float(rms) > prm.k_rms * s_med:
            break
        out.append((comp_sel, (n_, d_, rms)) + (((mom[0][0], mom[1][0], mom[2][0], q.mean(0)),) if moments else ()))
        if budget is not None:
            budget[0] -= 1
        covered = sum(int(q_[0].numel()) for q_ in out)
        if need and need - covered > (max_planes - len(out)) * comp_sel.numel():
            break
        keep = torch.ones(N, dtype=torch.bool, device=rem.device)
        keep[pos_sel] = False
        rem, P3, tol_r, inv_rr = rem[keep], P3[:, keep], tol_r[keep], inv_rr[keep]
    return out


def _ransac_planes_np(idx: Tensor, Pf: Tensor, sigf: Tensor, W: int, prm, generator: torch.Generator,
                      budget: list | None, n_hyp: int, n_score: int, max_planes: int, need: int, moments: bool = False):
    """:func:`ransac_planes` on the CPU with the compiled rounds (:mod:`.fits_jit`): the same draws
    (the torch generator), the same hypotheses, scores, inlier tests, connected sets (a compiled
    union-find that numbers and picks them as OpenCV's labels do) and refits, to float rounding."""
    from . import fits_jit as fj

    out = []
    Pn = Pf.detach().numpy()
    sn = sigf.detach().to(torch.float64).numpy()
    rem = idx.numpy()
    # the points, tolerances (in the points' dtype: the kernels test in it) and inverse ranges
    # (torch's rsqrt of the row sums, as the tensor path), in one compiled pass
    P3, tol_r, inv_rr = fj._ransac_points_kernel(Pn, sn, rem, float(prm.k_px), Pn.dtype.type(1.0))
    while rem.size >= prm.s_min_plane and len(out) < max_planes and (budget is None or budget[0] > 0):
        N = rem.size
        st = max(1, N // n_score)
        tri = torch.randint(0, N, (n_hyp, 3), generator=generator).numpy()
        # the hypotheses, then twice: inliers -> largest connected set -> refit (errors-in-variables
        # for a narrow face, see ransac_planes), in one compiled call
        status, comp, pos_sel, n_, d_, mu0, lam, med, m0, s1, s2 = fj._ransac_round_kernel(
            P3, tri, st, tol_r, inv_rr, rem, W, Pn, sn, int(prm.s_min_plane), float(prm.eiv_var))
        if status < 2:
            break
        rms = float(np.sqrt(lam[0]))
        ci = max(abs(float(n_ @ mu0)) / max(math.sqrt(float(mu0.dot(mu0))), 1e-12), 0.2)  # (np.linalg.norm computes it so)
        if rms > prm.k_rms * med * ci:
            break
        item = (torch.from_numpy(comp), (torch.from_numpy(n_.copy()), torch.tensor(d_, dtype=torch.float64),
                                         torch.tensor(rms, dtype=torch.float64)))
        if moments:  # the last refit's sums (the kernel's, in the order of the pixels)
            s1_, s2_ = torch.from_numpy(s1.copy()), torch.from_numpy(s2.copy())
            item = item + ((torch.tensor(float(m0), dtype=torch.float64), s1_, s2_, s1_ / float(m0)),)
        out.append(item)
        if budget is not None:
            budget[0] -= 1
        covered = sum(int(q_[0].numel()) for q_ in out)
        if need and need - covered > (max_planes - len(out)) * comp.size:
            break
        rem, P3, tol_r, inv_rr = fj._drop_kernel(rem, P3, tol_r, inv_rr, pos_sel)
    return out


#: slack (rad) of the strips' normal span against the points' arc about the fitted axis
#: (:func:`merge_cylinder_strips`; the strips' normal noise). ``scripts/diag_cylinder_tests.py``:
#: the groups the strip merge makes in the synthetic presets (seeds 0-2) turn their normals 10-48
#: deg *less* than their arc; a crease on TUM fr1_rpy frame 390 fitted by a 1.8 m cylinder, 74 deg
#: more.
_STRIP_SPAN_TOL = math.radians(10.0)


def _strip_normals_span(nrm: Tensor, a: Tensor) -> float:
    """Largest angle (rad) between the strips' normals ``(S,3)`` projected perpendicular to the axis."""
    a = a / a.norm().clamp_min(1e-30)
    p = nrm - (nrm @ a)[:, None] * a
    p = p / p.norm(dim=1, keepdim=True).clamp_min(1e-30)
    return float(torch.acos((p @ p.T).clamp(-1.0, 1.0)).max())


def merge_cylinder_strips(L: Tensor, P: Tensor, models, sig: Tensor, jump: Tensor, prm, max_groups: int = 4, max_angle: float = math.radians(60.0),
                          min_pairs: int = 3) -> Tensor:
    """Refinement of curved surfaces (6.54-6.55: "undoes the over-segmentation of curved surfaces"):
    a wide cylinder at low noise comes out of the block stages as planar strips along its axis (each
    strip is a plane within the noise). Touching plane segments whose normals differ by less than
    ``max_angle`` (the candidates; the cylinder test decides) are grouped (connected components of the depth-continuous border graph, SciPy); a
    group becomes one cylinder when a cylinder (axis = smallest-eigenvalue eigenvector of the strips'
    normal scatter, seeded RANSAC circle + Gauss-Newton refit) explains it (the tests of the curved
    stage: share, RMS, seen from outside), its residual sum of squares is at most 1.2x that of the
    strips' own planes (a crease of two planes is fitted far better by its planes) and the strips'
    normals turn about the axis by no more than the points go round it (each strip's normal is the
    radial direction at its place, plus ``_STRIP_SPAN_TOL``; a crease fitted by a wide, flat
    cylinder fails this).

    ``L (H,W)`` labels (merged ids), ``P (3,H,W)``, ``sig``/``jump (H,W)``. Returns new labels; the new
    cylinders are appended to ``models`` (the strips' ids are left unused)."""
    from .rings import edge_components
    from .graph import _gap_pairs
    from .grg import PLANE, CYL, plane_from_moments
    from .cells import pixels_in, unique_keys

    H, W = L.shape
    R = len(models)
    dev = L.device
    if R < 2:
        return L
    Lf = L.reshape(-1)
    Pf = P.reshape(3, -1)
    # the border graph on every 3rd row and column (candidate groups only; the fit decides)
    sub = 3
    Ls = L[::sub, ::sub].contiguous()
    Ws = Ls.shape[1]
    pa, pb = _gap_pairs(Ls, 1)
    pa = (pa // Ws) * sub * W + (pa % Ws) * sub
    pb = (pb // Ws) * sub * W + (pb % Ws) * sub
    la, lb = Lf[pa], Lf[pb]
    pl = models.type == PLANE
    m = (Pf[2, pa] - Pf[2, pb]).abs() <= sub * jump.reshape(-1)[pa]
    la, lb = la[m], lb[m]
    if la.numel() == 0:
        return L
    lo, hi = torch.minimum(la, lb), torch.maximum(la, lb)
    uk, cnt = unique_keys(lo * R + hi, R * R, return_counts=True)
    E0, E1 = uk // R, uk % R
    cosn = (models.n[E0] * models.n[E1]).sum(-1).abs()
    acc = pl[E0] & pl[E1] & (cnt >= min_pairs) & (cosn >= math.cos(max_angle)) & (cosn < math.cos(math.radians(2.0)))
    if not bool(acc.any()):
        return L
    nc, comp_t = edge_components(E0[acc], E1[acc], R)
    csize = torch.bincount(comp_t, minlength=nc)
    Lsf = Ls.reshape(-1)
    npx = torch.bincount(Lsf[Lsf >= 0], minlength=R).to(torch.float64) * sub * sub  # sizes from the subsample
    cpx = torch.zeros(nc, dtype=torch.float64, device=dev).index_add_(0, comp_t, npx)
    groups = torch.nonzero(csize >= 2).squeeze(1)
    if groups.numel() == 0:
        return L
    groups = groups[torch.argsort(-cpx[groups])][:max_groups]
    gen = torch.Generator().manual_seed(int(prm.seed) + 15485863)
    Lout = Lf.clone()
    Lf1 = Lf + 1  # shifted ids for the membership tables (index 0 = unlabelled)
    zero = torch.zeros((), dtype=torch.float64, device=dev)
    for g in groups.tolist():
        mem = torch.nonzero(comp_t == g).squeeze(1)
        if float(cpx[g]) < prm.s_min:
            continue
        inm = torch.zeros(R + 1, dtype=torch.bool, device=dev)
        inm[mem + 1] = True  # membership by a lookup table (torch.isin sorts the whole image)
        idx = pixels_in(inm, Lf1)
        st = max(1, idx.numel() // 4096)
        ids = idx[::st]
        pk = Pf.index_select(1, ids).T.to(torch.float64)
        sk = sig.reshape(-1)[ids].to(torch.float64)
        s_med = float(sk.median())
        w = npx[mem]
        nm = models.n[mem]
        M = (nm.T * w) @ nm
        a = torch.linalg.eigh(M)[1][:, 0]
        # pre-test (as in the curved stage): the group's best quadric leaves more than _CYL_PRE_RMS
        # noise bounds -> no cylinder fit (measured: accepted groups <= 1.6, rejected up to 38)
        n0 = torch.tensor([float(pk.shape[0])], dtype=torch.float64, device=dev)
        pn_, _, pmu_, _ = plane_from_moments(n0, pk.sum(0)[None], (pk.T @ pk)[None])
        _, rq_, _, _ = quadric_test(torch.zeros(pk.shape[0], dtype=torch.long, device=dev), pk.T, 1, pn_, pmu_)
        if float((rq_[0] / pk.shape[0]).sqrt()) > _CYL_PRE_RMS * s_med:
            _skip_cylinder_fit(pk.shape[0], gen)
            continue
        a, o, r, _ = fit_cylinder(pk, None, 2.0 * s_med, generator=gen, axis=a, inliers=False)
        a, o, r = refine_cylinder(pk, a, o, r)
        if not _cylinder_explains(pk, a, o, r, sk, s_med, prm):
            continue
        lab = Lf[ids]
        rp = (models.n[lab] * pk).sum(-1) + models.d[lab]
        rss_p = float((rp * rp).sum())
        rc = _cyl_residual(pk, a, o, r)
        if float((rc * rc).sum()) > 1.2 * rss_p:
            continue
        if _strip_normals_span(nm, a) > _arc_span(pk, a, o, 0.02) + _STRIP_SPAN_TOL:
            continue  # the strips turn more than the points go round the axis (2-98 % of them): no cylinder
        if not _bulges(pk, a, o, r, s_med, prm):
            continue  # the arc is flat within the noise: the strips stay planes
        # absorb the touching segments (silhouette strips, "other" slivers) that the cylinder
        # explains (>= cyl_share of their pixels within k_px sigma), and free pixels around it
        nbr = torch.unique(torch.cat([E1[torch.isin(E0, mem)], E0[torch.isin(E1, mem)]]))
        nbr = nbr[~torch.isin(nbr, mem) & (npx[nbr] < cpx[g])]
        grow = [idx]
        if nbr.numel():
            inb_ = torch.zeros(R + 1, dtype=torch.bool, device=dev)
            inb_[nbr + 1] = True
            nsel = pixels_in(inb_, Lf1)
        else:
            nsel = nbr
        nlab = Lf[nsel]
        for q in nbr.tolist():
            qi = nsel[nlab == q]
            qr = _cyl_residual(Pf.index_select(1, qi).T.to(torch.float64), a, o, r)
            if float((qr <= prm.k_px * sig.reshape(-1)[qi]).double().mean()) >= prm.cyl_share:
                grow.append(qi)
                models.m0[q] = 0
        rows, cols = idx // W, idx % W
        r0, r1 = max(int(rows.min()) - 3, 0), min(int(rows.max()) + 4, H)
        c0, c1 = max(int(cols.min()) - 3, 0), min(int(cols.max()) + 4, W)
        fr_ = torch.nonzero(L[r0:r1, c0:c1] < 0)
        fi = (fr_[:, 0] + r0) * W + fr_[:, 1] + c0
        fi = fi[Pf[2, fi] > 0]
        if fi.numel():
            fres = _cyl_residual(Pf.index_select(1, fi).T.to(torch.float64), a, o, r)
            grow.append(fi[fres <= prm.k_px * sig.reshape(-1)[fi]])
        idx = torch.cat(grow)
        allp = Pf.index_select(1, idx).T.to(torch.float64)
        sid = models.add(CYL, a, zero, o, r, *_moments(allp), s=rc.pow(2).mean().sqrt())
        Lout[idx] = sid
        models.m0[mem] = 0
    return Lout.view(H, W)


def refine_cylinder(pts: Tensor, a: Tensor, o: Tensor, r: Tensor, iters: int = 4) -> tuple[Tensor, Tensor, Tensor]:
    """Gauss-Newton refit of a cylinder (axis, origin, radius) to points ``(N,3)``.

    The axis is parametrised by two small rotations about axes perpendicular to it, the origin by
    two offsets perpendicular to it; the residual is ``|dist(p, axis)| - r``."""
    tmp = torch.tensor([1.0, 0.0, 0.0], dtype=pts.dtype, device=pts.device)
    if float(a[0].abs()) > 0.9:
        tmp = torch.tensor([0.0, 1.0, 0.0], dtype=pts.dtype, device=pts.device)
    stride = -(-pts.shape[0] // (2 * _FIT_MAX))  # a regular subsample of at most 2 _FIT_MAX points
    if pts.device.type == "cpu" and pts.dtype == torch.float64 and not (pts.requires_grad or a.requires_grad or o.requires_grad
                                                                        or torch.is_tensor(r) and r.requires_grad):
        from . import fits_jit

        if fits_jit.available():  # the same steps as one compiled loop (fits_jit.py)
            return fits_jit.refine_cylinder_np(pts, a, o, r, iters, stride)
    c = pts.mean(0)
    pts = pts[::stride]
    for _ in range(iters):
        e1 = torch.linalg.cross(a, tmp)
        e1 = e1 / e1.norm()
        e2 = torch.linalg.cross(a, e1)

        q = pts - o
        al = q @ a
        w = q - al[:, None] * a
        rho = ((w * w) @ torch.ones(3, dtype=w.dtype, device=w.device)).sqrt().clamp_min(1e-12)
        u = w / rho[:, None]
        ue1, ue2 = u @ e1, u @ e2
        J = torch.stack([-al * ue1, -al * ue2, -ue1, -ue2, -torch.ones_like(rho)], 1)
        f0 = rho - r
        Hm = J.T @ J + 1e-9 * torch.eye(5, dtype=pts.dtype, device=pts.device)
        step = -torch.linalg.solve(Hm, J.T @ f0)
        a = a + step[0] * e1 + step[1] * e2
        a = a / a.norm()
        o = o + step[2] * e1 + step[3] * e2
        r = r + step[4]
        if float(step.detach().abs().max()) < 1e-7:
            break
    # keep the origin as the foot of the points' centroid on the axis
    o = o + ((c - o) @ a) * a
    return a, o, r


def curved_plane_segments(L: Tensor, P: Tensor, models, sig: Tensor, noise, prm, ratio: float = 1.25, max_cand: int = 8) -> Tensor:
    """Plane segments that are one cylinder each (a thin cylinder far away: its blocks pass as planar
    within the noise, and the block stage grows it into one plane segment whose residual is well above
    the noise). Candidates: plane segments of ``s_min`` to ``_RANSAC_MAX_PX`` pixels whose RMS exceeds
    ``ratio`` times the expected noise ``sigma_eff(z) cos`` (at most ``max_cand``, the largest ratios
    first), pre-tested all at once: the quadric (:func:`quadric_test`) takes 10 % off the plane's RMS
    and leaves at most ``_CYL_PRE_RMS`` noise bounds. A candidate becomes a cylinder when it passes
    the curved stage's tests: a cylinder about the quadric's zero-curvature direction explains it
    (share, RMS, plausible radius, seen from outside: here with the silhouette tolerance of
    :func:`_cylinder_explains`, since a far thin cylinder's fitted origin is off by a noise bound),
    its cross-section is a circle (:func:`_profile_fits`: with that tolerance a square table leg
    seen edge-on would pass), its arc bulges beyond the noise (:func:`_bulges`), its RMS is below
    ``curved_rms_ratio`` times the plane's (with two parameters
    more over >= ``s_min`` points, always significant by BIC), no sphere fits clearly better
    (:func:`_sphere_fits_better`) and, when it leaves more than 3/4 of the noise, a few planes do not
    explain it better (:func:`_planes_explain_better`).

    ``L (H,W)`` labels, ``P (3,H,W)``, ``sig (H,W)`` noise bounds (m), ``noise``: the frame's
    :class:`.cells.NoiseModel`. Returns new labels; each new cylinder is appended to ``models`` (the
    plane's id is left unused)."""
    from .grg import PLANE, CYL, OTHER, plane_from_moments
    from .cells import cos_incidence, flat_nonzero, label_sizes, relabel

    R = len(models)
    if R == 0 or max_cand <= 0:
        return L
    dev = L.device
    Lf = L.reshape(-1)
    Pf = P.reshape(3, -1)
    cnt = label_sizes(Lf, R)
    cand = (models.type == PLANE) & (cnt >= prm.s_min) & (cnt <= _RANSAC_MAX_PX)
    if not bool(cand.any()):
        return L
    # pre-selection by the model's fit RMS against the noise at its centroid (moments of the model
    # table); the tests below measure both on the segment's pixels
    ci = torch.nonzero(cand).squeeze(1)
    mu = models.m1[ci] / models.m0[ci].clamp_min(1)[:, None]
    q = models.s[ci] / (noise(mu[:, 2].clamp_min(1e-3)) * cos_incidence(models.n[ci], mu)).clamp_min(1e-12)
    keep = q > 0.9 * ratio
    ci, q = ci[keep], q[keep]
    if ci.numel() == 0:
        return L
    ci = ci[torch.argsort(-q)][:max_cand]
    C = int(ci.numel())
    # the candidates' pixels in one pass (a lookup table of candidate numbers), grouped by candidate
    tab = torch.full((R,), -1, dtype=torch.long, device=dev)
    tab[ci] = torch.arange(C, device=dev)
    cl = relabel(Lf, tab)
    idx = flat_nonzero(cl >= 0)
    cid = cl[idx]
    order = torch.argsort(cid, stable=True)
    idx, cid = idx[order], cid[order]
    pts = Pf.index_select(1, idx).to(torch.float64)  # (3,N)
    m0, m1, m2 = _bin_moments(cid, pts, C)
    pn, _, pmu, lam = plane_from_moments(m0, m1, m2)
    p_rms = lam[:, 0].clamp_min(0).sqrt()
    sg = sig.reshape(-1)[idx].to(torch.float64)
    parts = torch.split(torch.arange(idx.numel(), device=dev), torch.bincount(cid, minlength=C).tolist())
    s_med = torch.stack([sg[pp].median() for pp in parts])
    rss_p, rss_q, _, t_q = quadric_test(cid, pts, C, pn, pmu)
    # cheap pre-tests before the cylinder fits: the plane leaves more than `ratio` noise bounds; the
    # quadric takes 10 % off its RMS (a flat but rough segment does not; a half-turn cylinder, which
    # a quadric follows only roughly, does) and leaves at most _CYL_PRE_RMS noise bounds
    go = ((p_rms > ratio * s_med * cos_incidence(pn, pmu)) & (rss_q <= _QUAD_PRE_RSS * rss_p)
          & ((rss_q / m0.clamp_min(1)).sqrt() <= _CYL_PRE_RMS * s_med))
    gen = torch.Generator().manual_seed(int(prm.seed) + 32452843)
    gen_r = torch.Generator().manual_seed(int(prm.seed) + 49979687)
    H, W = L.shape
    sigf, half = None, {}
    Lout = Lf.clone()
    zero = torch.zeros((), dtype=torch.float64, device=dev)
    for j in torch.nonzero(go).squeeze(1).tolist():
        pp = parts[j]
        pk, sk, sm = pts[:, pp].T, sg[pp], float(s_med[j])
        a, o, r, _ = fit_cylinder(pk, None, 2.0 * sm, generator=gen, axis=t_q[j], inliers=False)
        a, o, r = refine_cylinder(pk, a, o, r)
        ok_e, e_rms = _cylinder_explains_rms(pk, a, o, r, sk, sm, prm, silhouette=True)
        if not ok_e or not _bulges(pk, a, o, r, sm, prm) or not _profile_fits(pk, a, o, r):
            continue
        c_rms = e_rms if e_rms is not None else float(_cyl_residual(pk, a, o, r).pow(2).mean().sqrt())
        if c_rms >= prm.curved_rms_ratio * float(p_rms[j]):
            continue
        sph = _sphere_fits_better(pk, c_rms, prm)
        if sph is not None:
            # a ball (doubly curved): "other", as the curved stage's doubly curved components, when
            # its sphere explains it within the noise (RMS <= k_rms noise bounds, plausible radius)
            _, R_s, s_rms = sph
            if float(s_rms) <= prm.k_rms * sm and _CYL_R_MIN < float(R_s) < _CYL_R_MAX:
                sid = models.add(OTHER, torch.zeros(3, dtype=torch.float64, device=dev), zero, m1[j] / m0[j], zero, m0[j], m1[j], m2[j])
                Lout[idx[pp]] = sid
                models.m0[int(ci[j])] = 0
            continue
        # as in the curved stage: a cylinder that leaves more than 3/4 of the noise may be a crease
        # of planes (a box face with a sliver of its grazing top); the piecewise-planar one then wins
        if c_rms > 0.75 * sm:
            if sigf is None:
                sigf = sig.reshape(-1).to(torch.float64)
            if _planes_explain_better(idx[pp], lambda q, a=a, o=o, r=r: _cyl_residual(q, a, o, r), Pf, sigf, H, W, prm, gen_r, half=half):
                continue
        sid = models.add(CYL, a, zero, o, r, m0[j], m1[j], m2[j], s=torch.tensor(c_rms, dtype=torch.float64, device=dev))
        Lout[idx[pp]] = sid
        models.m0[int(ci[j])] = 0
    return Lout.view_as(L)
