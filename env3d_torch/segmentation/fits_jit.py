"""Compiled (numba) circle and cylinder fits of the curved-surface stage, CPU, no autograd.

:func:`.ransac.ransac_circle` after its random draws and :func:`.classify.refine_cylinder` are a
few dozen tiny tensor operations each (3x3 / 5x5 normal equations, a handful of Gauss-Newton steps),
where the per-operation overhead of torch is most of the time. These are the
same computations as plain loops: the same random draws (taken by the torch generator beforehand),
the same steps and stopping rules; the values agree to float rounding (tested). The torch versions
stay for other devices and for autograd.
"""
from __future__ import annotations

import numpy as np

from .rings import (available, jit_all, _add_point, _sym3, _symmetrize, _region_moments_kernel, _noise_kernel, _edge_components_kernel,
                    _smooth_pairs_kernel, _border_step_kernel, _uf_root)

__all__ = ["ransac_circle_np", "refine_cylinder_np", "available"]


def _add_normal_equations(M, g, J, f):
    """Adds one row ``J (n,)`` with residual ``f`` to the least-squares normal equations: ``g +=
    J f`` and the upper triangle of ``M (n,n) += J J^T`` (:func:`_mirror_upper` fills the lower)."""
    n = J.shape[0]
    for p in range(n):
        g[p] += J[p] * f
        for s in range(p, n):
            M[p, s] += J[p] * J[s]


def _mirror_upper(M):
    """The lower triangle of the square ``M`` from its upper one, in place."""
    for p in range(M.shape[0]):
        for s in range(p):
            M[p, s] = M[s, p]


def _solve3(A, b):
    """Solution of the 3x3 normal equations from :func:`_add_normal_equations` (lower triangle
    mirrored, ``1e-12`` ridge as the torch fits)."""
    _mirror_upper(A)
    for k in range(3):
        A[k, k] += 1e-12
    return np.linalg.solve(A, b)


def _kasa(x, y):
    """Algebraic circle fit of points ``x, y (n,)``: centre ``(cx, cy)``, radius."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    J = np.ones(3)  # the row (x, y, 1)
    for i in range(x.size):
        xi, yi = x[i], y[i]
        J[0], J[1] = xi, yi
        _add_normal_equations(A, b, J, xi * xi + yi * yi)
    s = _solve3(A, b)
    cx, cy = s[0] / 2, s[1] / 2
    rr = s[2] + cx * cx + cy * cy
    if rr < 1e-18:
        rr = 1e-18
    return cx, cy, np.sqrt(rr)


def _refine_circle(x, y, cx, cy, r, iters, step_tol):
    """Gauss-Newton on ``|xy - c| - r`` (:func:`.ransac.refine_circle`)."""
    J = np.ones(3)  # the row (dx / rho, dy / rho, 1)
    for _ in range(iters):
        A = np.zeros((3, 3))
        b = np.zeros(3)
        for i in range(x.size):
            dx, dy = x[i] - cx, y[i] - cy
            rho = np.sqrt(dx * dx + dy * dy)
            if rho < 1e-12:
                rho = 1e-12
            J[0], J[1] = dx / rho, dy / rho
            _add_normal_equations(A, b, J, rho - r)
        st = _solve3(A, b)
        cx += st[0]
        cy += st[1]
        r += st[2]
        if step_tol > 0 and max(abs(st[0]), abs(st[1]), abs(st[2])) < step_tol:
            break
    return cx, cy, r


def _ransac_circle_kernel(x, y, idx, sel, tol):
    """:func:`.ransac.ransac_circle` after its draws: ``idx (h,3)`` hypothesis triples, ``sel`` the
    scoring subsample (empty = all points). Returns ``cx, cy, r, inliers (N,)``."""
    N = x.size
    sx, sy = (x, y) if sel.size == 0 else (x[sel], y[sel])
    best, best_s = 0, -np.inf
    hc = np.empty((idx.shape[0], 3))
    for h in range(idx.shape[0]):
        tx = np.array([x[idx[h, 0]], x[idx[h, 1]], x[idx[h, 2]]])
        ty = np.array([y[idx[h, 0]], y[idx[h, 1]], y[idx[h, 2]]])
        cx, cy, r = _kasa(tx, ty)
        hc[h, 0], hc[h, 1], hc[h, 2] = cx, cy, r
        cnt = 0
        for i in range(sx.size):
            dx, dy = sx[i] - cx, sy[i] - cy
            if abs(np.sqrt(dx * dx + dy * dy) - r) < tol:
                cnt += 1
        s = cnt - 1e-6 * r
        if not np.isfinite(s):
            s = -1.0
        if s > best_s:  # the first maximum
            best_s = s
            best = h
    cx, cy, r = hc[best, 0], hc[best, 1], hc[best, 2]
    inl = np.empty(N, np.bool_)
    for i in range(N):
        dx, dy = x[i] - cx, y[i] - cy
        inl[i] = abs(np.sqrt(dx * dx + dy * dy) - r) < 2 * tol
    if inl.sum() < 3:
        inl[:] = True
    xi, yi = x[inl], y[inl]
    cx, cy, r = _kasa(xi, yi)
    stol = 1e-4 * tol
    cx, cy, r = _refine_circle(xi, yi, cx, cy, r, 4, stol)
    for i in range(N):
        dx, dy = x[i] - cx, y[i] - cy
        inl[i] = abs(np.sqrt(dx * dx + dy * dy) - r) < 2.5 * tol
    if inl.sum() >= 3:
        cx, cy, r = _refine_circle(x[inl], y[inl], cx, cy, r, 2, stol)
    return cx, cy, r, inl


def _refine_cylinder_kernel(pts, a, o, r, iters, step):
    """:func:`.classify.refine_cylinder` on ``pts (N,3)``: the centroid of all points, the
    Gauss-Newton steps on every ``step``-th one."""
    tmp = np.array([1.0, 0.0, 0.0])
    if abs(a[0]) > 0.9:
        tmp = np.array([0.0, 1.0, 0.0])
    c = np.zeros(3)
    for i in range(pts.shape[0]):
        c[0] += pts[i, 0]
        c[1] += pts[i, 1]
        c[2] += pts[i, 2]
    c /= pts.shape[0]
    a = a.copy()
    o = o.copy()
    for _ in range(iters):
        e1 = np.cross(a, tmp)
        e1 /= np.sqrt((e1 * e1).sum())
        e2 = np.cross(a, e1)
        Hm = np.zeros((5, 5))
        g = np.zeros(5)
        J = np.empty(5)
        a0, a1, a2 = a[0], a[1], a[2]
        o0, o1, o2 = o[0], o[1], o[2]
        for i in range(0, pts.shape[0], step):  # scalars only: no per-point arrays
            q0, q1, q2 = pts[i, 0] - o0, pts[i, 1] - o1, pts[i, 2] - o2
            al = q0 * a0 + q1 * a1 + q2 * a2
            w0, w1, w2 = q0 - al * a0, q1 - al * a1, q2 - al * a2
            rho = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
            if rho < 1e-12:
                rho = 1e-12
            u0, u1, u2 = w0 / rho, w1 / rho, w2 / rho
            ue1 = u0 * e1[0] + u1 * e1[1] + u2 * e1[2]
            ue2 = u0 * e2[0] + u1 * e2[1] + u2 * e2[2]
            J[0], J[1], J[2], J[3], J[4] = -al * ue1, -al * ue2, -ue1, -ue2, -1.0
            _add_normal_equations(Hm, g, J, rho - r)
        _mirror_upper(Hm)
        for p in range(5):
            Hm[p, p] += 1e-9
        st = -np.linalg.solve(Hm, g)
        a = a + st[0] * e1 + st[1] * e2
        a /= np.sqrt((a * a).sum())
        o = o + st[2] * e1 + st[3] * e2
        r = r + st[4]
        if np.abs(st).max() < 1e-7:
            break
    o = o + ((c - o) * a).sum() * a
    return a, o, r


def _fit_cylinder_kernel(pts, ax, unit, st, idx, sel, tol):
    """:func:`.classify.fit_cylinder` on ``pts (N,3)`` about the axis direction ``ax (3,)`` (a unit
    vector already with ``unit``, else normalised) after
    its circle's draws (``idx``, ``sel`` as :func:`_ransac_circle_kernel` takes them): the unit
    axis, a basis across it, the points about their centroid projected on it (every ``st``-th),
    the RANSAC circle there, its centre back in 3-D. Returns ``(a (3,), o (3,), r)``."""
    N = pts.shape[0]
    nrm = 1.0 if unit else np.sqrt(ax[0] * ax[0] + ax[1] * ax[1] + ax[2] * ax[2])
    a = np.array([ax[0] / nrm, ax[1] / nrm, ax[2] / nrm])
    t0, t1, t2 = (0.0, 1.0, 0.0) if abs(a[0]) > 0.9 else (1.0, 0.0, 0.0)
    e1 = np.array([a[1] * t2 - a[2] * t1, a[2] * t0 - a[0] * t2, a[0] * t1 - a[1] * t0])
    n1 = np.sqrt(e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2])
    e1 /= n1
    e2 = np.array([a[1] * e1[2] - a[2] * e1[1], a[2] * e1[0] - a[0] * e1[2], a[0] * e1[1] - a[1] * e1[0]])
    c0 = np.zeros(3)
    for i in range(N):
        for u in range(3):
            c0[u] += pts[i, u]
    c0 /= N
    m = (N + st - 1) // st
    x = np.empty(m)
    y = np.empty(m)
    for j in range(m):
        i = j * st
        q0, q1, q2 = pts[i, 0] - c0[0], pts[i, 1] - c0[1], pts[i, 2] - c0[2]
        x[j] = q0 * e1[0] + q1 * e1[1] + q2 * e1[2]
        y[j] = q0 * e2[0] + q1 * e2[1] + q2 * e2[2]
    cx, cy, r, _ = _ransac_circle_kernel(x, y, idx, sel, tol)
    o = np.array([c0[0] + cx * e1[0] + cy * e2[0], c0[1] + cx * e1[1] + cy * e2[1], c0[2] + cx * e1[2] + cy * e2[2]])
    return a, o, r


def _quadric_residual_kernel(pk, sol, e1, e2, n, mu):
    """:func:`.classify.quadric_residual` of ``pk (N,3)``: ``|quadric(u, v) - w|`` in the tangent
    frame ``e1, e2, n`` about ``mu`` (the tensor formula's order of operations)."""
    N = pk.shape[0]
    out = np.empty(N)
    for i in range(N):
        q0, q1, q2 = pk[i, 0] - mu[0], pk[i, 1] - mu[1], pk[i, 2] - mu[2]
        u = q0 * e1[0] + q1 * e1[1] + q2 * e1[2]
        v = q0 * e2[0] + q1 * e2[1] + q2 * e2[2]
        w = q0 * n[0] + q1 * n[1] + q2 * n[2]
        out[i] = abs(sol[0] * u * u + sol[1] * u * v + sol[2] * v * v + sol[3] * u + sol[4] * v + sol[5] - w)
    return out


def _within_noise_kernel(res, sig, kp, share, n_min, rms_max):
    """:func:`.classify._fits_within_noise`: at least ``max(n_min, int(share N))`` of the
    distances ``res (N,)`` within ``kp sig`` (``sig``'s dtype, as the tensor code multiplies), and
    their RMS within ``rms_max``."""
    N = res.size
    s = 0.0
    m = 0
    for i in range(N):
        if res[i] <= kp * sig[i]:
            s += res[i] * res[i]
            m += 1
    if m < max(n_min, int(share * N)) or m == 0:
        return False
    return np.sqrt(s / m) <= rms_max


def _lerp(a, b, w):
    """``a + w (b - a)`` as torch.lerp evaluates it (from the nearer end)."""
    return a + w * (b - a) if w < 0.5 else b - (b - a) * (1.0 - w)


def _arc_span_kernel(pts, ax, o, trim):
    """:func:`..primitives.cylinder.angular_coverage` with ``trim`` (no mask) of ``pts (N,3)``
    about the axis ``ax`` through ``o``: the signed angles from the points' mean direction (the
    same tangent basis), then the span between the ``trim`` and ``1 - trim`` quantiles (linear
    interpolation, as torch.quantile)."""
    N = pts.shape[0]
    if N == 0:
        return 0.0
    nv = max(np.sqrt(ax[0] * ax[0] + ax[1] * ax[1] + ax[2] * ax[2]), 1e-30)
    v0, v1, v2 = ax[0] / nv, ax[1] / nv, ax[2] / nv
    k = 0  # the coordinate axis least aligned with v (the first of equal minima)
    if abs(v1) < abs(v0):
        k = 1
    if abs(v2) < (abs(v0) if k == 0 else abs(v1)):
        k = 2
    e0, e1, e2 = (1.0 if k == 0 else 0.0), (1.0 if k == 1 else 0.0), (1.0 if k == 2 else 0.0)
    b0, b1, b2 = v1 * e2 - v2 * e1, v2 * e0 - v0 * e2, v0 * e1 - v1 * e0
    nb = max(np.sqrt(b0 * b0 + b1 * b1 + b2 * b2), 1e-30)
    b0, b1, b2 = b0 / nb, b1 / nb, b2 / nb
    c0, c1, c2 = v1 * b2 - v2 * b1, v2 * b0 - v0 * b2, v0 * b1 - v1 * b0
    u = np.empty(N)
    w = np.empty(N)
    su = 0.0
    sw = 0.0
    for i in range(N):
        p0, p1, p2 = pts[i, 0] - o[0], pts[i, 1] - o[1], pts[i, 2] - o[2]
        x = p0 * b0 + p1 * b1 + p2 * b2
        y = p0 * c0 + p1 * c1 + p2 * c2
        nr = max(np.sqrt(x * x + y * y), 1e-30)
        u[i] = x / nr
        w[i] = y / nr
        su += u[i]
        sw += w[i]
    nm = max(np.sqrt(su * su + sw * sw), 1e-30)
    m0, m1 = su / nm, sw / nm
    ang = np.empty(N)
    for i in range(N):
        ang[i] = np.arctan2(u[i] * m1 - w[i] * m0, u[i] * m0 + w[i] * m1)
    ang.sort()
    q = np.empty(2)
    for t in range(2):
        pos = (trim if t == 0 else 1.0 - trim) * (N - 1)
        lo = int(np.floor(pos))
        hi = min(lo + 1, N - 1)
        q[t] = _lerp(ang[lo], ang[hi], pos - lo)
    return max(q[1] - q[0], 0.0)


def _cylinder_explains_kernel(pk, a, o, r, sig, kp, share, n_min, rms_max, silhouette, tol, need):
    """:func:`.classify._cylinder_explains` after its radius test, one pass over ``pk (N,3)``
    (float64) with the noise bounds ``sig (N,)`` (their dtype; ``kp`` in it, as the tensor code
    multiplies): the distances ``| |w| - r |`` (``w`` the part of ``pk - o`` across the axis ``a``),
    the share and RMS within ``kp sig``, then the share of radial directions facing the camera
    (``w . p < 0``; with ``silhouette``, ``cos(w, p) < tol``) against ``need``. Returns
    ``(explains, rms)``, ``rms`` of all the distances (the RMS the callers compare next)."""
    N = pk.shape[0]
    res = np.empty(N)
    dots = np.empty(N)
    ws = np.empty(N)
    s_in = 0.0
    s_all = 0.0
    n_in = 0
    for i in range(N):
        q0 = pk[i, 0] - o[0]
        q1 = pk[i, 1] - o[1]
        q2 = pk[i, 2] - o[2]
        al = q0 * a[0] + q1 * a[1] + q2 * a[2]
        w0 = q0 - al * a[0]
        w1 = q1 - al * a[1]
        w2 = q2 - al * a[2]
        ww = w0 * w0 + w1 * w1 + w2 * w2
        e = abs(np.sqrt(ww) - r)
        res[i] = e
        ws[i] = ww
        dots[i] = w0 * pk[i, 0] + w1 * pk[i, 1] + w2 * pk[i, 2]
        s_all += e * e
        if e <= kp * sig[i]:
            s_in += e * e
            n_in += 1
    rms = np.sqrt(s_all / N) if N > 0 else 0.0
    if n_in < max(n_min, int(share * N)) or n_in == 0:
        return False, rms
    if np.sqrt(s_in / n_in) > rms_max:
        return False, rms
    m = 0
    for i in range(N):
        if silhouette:
            pp = pk[i, 0] * pk[i, 0] + pk[i, 1] * pk[i, 1] + pk[i, 2] * pk[i, 2]
            den = np.sqrt(ws[i]) * np.sqrt(pp)
            if den < 1e-12:
                den = 1e-12
            if dots[i] / den < tol:
                m += 1
        elif dots[i] < 0:
            m += 1
    return m / N >= need, rms


jit_all(globals(), ("_solve3", "_kasa", "_refine_circle", "_ransac_circle_kernel", "_refine_cylinder_kernel",
                    "_cylinder_explains_kernel", "_fit_cylinder_kernel", "_lerp", "_arc_span_kernel",
                    "_quadric_residual_kernel", "_within_noise_kernel"))


def ransac_circle_np(xy, idx, sel, tol: float):
    """``xy (N,2)`` float64 CPU tensor, the draws ``idx (h,3)`` / ``sel (m,)`` (or None) as
    :func:`.ransac.ransac_circle` takes them; returns its ``(centre (2,), radius (), inliers (N,))``."""
    import torch

    x = xy.detach().to(torch.float64)
    X = np.ascontiguousarray(x[:, 0].numpy())
    Y = np.ascontiguousarray(x[:, 1].numpy())
    s = np.zeros(0, np.int64) if sel is None else sel.numpy().astype(np.int64)
    cx, cy, r, inl = _ransac_circle_kernel(X, Y, idx.numpy().astype(np.int64), s, float(tol))
    return (torch.tensor([cx, cy], dtype=xy.dtype), torch.tensor(r, dtype=xy.dtype), torch.from_numpy(inl))


def refine_cylinder_np(pts, a, o, r, iters: int, step: int):
    """:func:`.classify.refine_cylinder` compiled (float64 CPU tensors, no autograd)."""
    import torch

    a2, o2, r2 = _refine_cylinder_kernel(np.ascontiguousarray(pts.detach().to(torch.float64).numpy()),
                                         a.detach().to(torch.float64).numpy(), o.detach().to(torch.float64).numpy(),
                                         float(r), int(iters), int(step))
    dt = pts.dtype
    return torch.from_numpy(a2).to(dt), torch.from_numpy(o2).to(dt), torch.tensor(r2, dtype=dt)


# ------------------------------------------------------------------ sequential RANSAC planes
def _plane_hyp_kernel(P3, tri, st, tol):
    """One round of :func:`.classify.ransac_planes` after its draws: the ``tri (h,3)`` 3-point plane
    hypotheses of the points ``P3 (3,N)`` (float64), scored on every ``st``-th point in the points'
    dtype (``tol (N,)`` in that dtype too; inlier when ``|n.p + d| <= tol cos``, ``cos`` the incidence at the subsample's mean ray,
    at least 0.2). Returns the first best hypothesis ``h``, its score (-1: degenerate), ``n (3,)``,
    ``d``."""
    nh_ = tri.shape[0]
    N = P3.shape[1]
    nh = np.zeros((nh_, 3))
    dh = np.zeros(nh_)
    good = np.zeros(nh_, np.bool_)
    for h in range(nh_):
        i, j, k = tri[h, 0], tri[h, 1], tri[h, 2]
        ax, ay, az = np.float64(P3[0, i]), np.float64(P3[1, i]), np.float64(P3[2, i])
        ux, uy, uz = P3[0, j] - ax, P3[1, j] - ay, P3[2, j] - az
        vx, vy, vz = P3[0, k] - ax, P3[1, k] - ay, P3[2, k] - az
        cx, cy, cz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        nn = np.sqrt(cx * cx + cy * cy + cz * cz)
        good[h] = nn > 1e-9
        nn = max(nn, 1e-30)
        nh[h, 0], nh[h, 1], nh[h, 2] = cx / nn, cy / nn, cz / nn
        dh[h] = -(nh[h, 0] * ax + nh[h, 1] * ay + nh[h, 2] * az)
    rx, ry, rz, m = 0.0, 0.0, 0.0, 0
    for i in range(0, N, st):
        rx += P3[0, i]
        ry += P3[1, i]
        rz += P3[2, i]
        m += 1
    rx, ry, rz = rx / m, ry / m, rz / m
    rn = max(np.sqrt(rx * rx + ry * ry + rz * rz), 1e-12)
    n_dt = nh.astype(P3.dtype)
    d_dt = dh.astype(P3.dtype)
    t_dt = tol  # in the points' dtype (the caller converts once)
    # the scored subsample as contiguous columns (the same values: the counting loop vectorises)
    xs = np.empty(m, P3.dtype)
    ys = np.empty(m, P3.dtype)
    zs = np.empty(m, P3.dtype)
    ts = np.empty(m, P3.dtype)
    j = 0
    for i in range(0, N, st):
        xs[j], ys[j], zs[j], ts[j] = P3[0, i], P3[1, i], P3[2, i], t_dt[i]
        j += 1
    best, best_s = 0, -2
    for h in range(nh_):
        c = max(abs(nh[h, 0] * rx + nh[h, 1] * ry + nh[h, 2] * rz) / rn, 0.2)
        c_dt = np.array([c]).astype(P3.dtype)[0]
        n0, n1, n2, d0 = n_dt[h, 0], n_dt[h, 1], n_dt[h, 2], d_dt[h]
        cnt = 0
        for i in range(m):
            dot = xs[i] * n0 + ys[i] * n1 + zs[i] * n2
            cnt += abs(dot + d0) <= ts[i] * c_dt
        s = cnt if good[h] else -1
        if s > best_s:  # the first maximum
            best_s, best = s, h
    return best, best_s, nh[best].copy(), dh[best]


def _ransac_points_kernel(Pn, sn, rem, kp, one):
    """The sequential RANSAC planes' point table (:func:`.classify._ransac_planes_np`) of the
    pixels ``rem (N,)``: their points ``P3 (3,N)`` in ``Pn``'s dtype, the inlier tolerances
    ``kp sn[rem]`` (float64 products rounded to that dtype) and the inverse ranges
    ``one / sqrt((x x + y y) + z z)`` in that dtype (``one`` a 1 of it): the values NumPy's
    gather and torch's ``pow(2).sum(0).rsqrt()`` give."""
    N = rem.size
    P3 = np.empty((3, N), Pn.dtype)
    tol = np.empty(N, Pn.dtype)
    inv = np.empty(N, Pn.dtype)
    for i in range(N):
        p = rem[i]
        x, y, z = Pn[0, p], Pn[1, p], Pn[2, p]
        P3[0, i], P3[1, i], P3[2, i] = x, y, z
        tol[i] = kp * sn[p]
        inv[i] = one / np.sqrt(x * x + y * y + z * z)
    return P3, tol, inv


def _drop_kernel(rem, P3, tol_r, inv_rr, pos_sel):
    """The remaining points of the sequential RANSAC planes without the positions ``pos_sel``
    (those of the plane just taken): ``rem (N,)``, ``P3 (3,N)``, ``tol_r (N,)``, ``inv_rr (N,)``
    compacted in their order (as boolean-mask indexing)."""
    N = rem.size
    keep = np.ones(N, np.bool_)
    for i in range(pos_sel.size):
        keep[pos_sel[i]] = False
    m = 0
    for i in range(N):
        if keep[i]:
            m += 1
    rem2 = np.empty(m, rem.dtype)
    P2 = np.empty((3, m), P3.dtype)
    t2 = np.empty(m, tol_r.dtype)
    i2 = np.empty(m, inv_rr.dtype)
    j = 0
    for i in range(N):
        if keep[i]:
            rem2[j] = rem[i]
            P2[0, j], P2[1, j], P2[2, j] = P3[0, i], P3[1, i], P3[2, i]
            t2[j] = tol_r[i]
            i2[j] = inv_rr[i]
            j += 1
    return rem2, P2, t2, i2


def _ransac_round_kernel(P3, tri, st, tol_r, inv_rr, rem, W, Pf, sigf, s_min, eiv_var):
    """One plane of :func:`.classify._ransac_planes_np` after its draws ``tri``: the hypotheses
    (:func:`_plane_hyp_kernel`), then twice the inliers, their largest connected set and its refit
    (errors-in-variables when its narrow in-plane variance is below ``eiv_var`` squared median noise
    bounds). The same calls in the same order as the Python loop did, in one call. Returns ``(status,
    comp, pos_sel, normal (3,), d, centroid (3,), eigenvalues (3,), median noise bound, count, sums
    (3,), raw second moments (3,3))``; ``status`` 0 when the best hypothesis explains fewer than
    ``s_min`` pixels (the loop stops), 1 when the inliers or the set fall below ``s_min``, 2 for a
    plane (its tests against the noise follow in the caller)."""
    _, sc, n_, d_ = _plane_hyp_kernel(P3, tri, st, tol_r)
    status = 0 if sc * st < s_min else 2
    d = float(d_)
    comp = pos_sel = np.zeros(0, np.int64)
    mu0, lam, s1, s2 = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros((3, 3))
    m0, med = 0.0, 0.0
    for _ in range(2 if status else 0):  # inliers -> largest connected set -> refit
        pos, rr, cc, bh, bw = _plane_inliers_kernel(P3, tol_r, inv_rr, n_, d, rem, W)
        if pos.size < s_min:
            status = 1
            break
        comp, pos_sel, m0, s1, s2, med = _largest_set_kernel(rr, cc, bh, bw, pos, rem, Pf, sigf)
        n_, d, mu0, lam = _plane_fit_kernel(m0, s1, s2, False)
        if lam[1] < eiv_var * (med * med):
            n_, d, mu0, lam = _plane_fit_kernel(m0, s1, s2, True)
    if status == 2 and comp.size < s_min:
        status = 1
    return status, comp, pos_sel, n_, d, mu0, lam, med, m0, s1, s2


def _sphere_fit_kernel(P):
    """:func:`.classify.sphere_fit` of ``P (N,3)`` float64: the algebraic least-squares sphere
    ``|q|^2 = 2 c.q + k`` on the centred points ``q``, solved on its 4x4 normal equations by
    ``np.linalg.lstsq`` (torch solves the same problem by QR on the points: the values agree to
    float rounding). Returns ``(center (3,), radius, rms of the radial residuals)``."""
    n = P.shape[0]
    c0 = np.zeros(3)
    for i in range(n):
        for a in range(3):
            c0[a] += P[i, a]
    c0 /= n
    M = np.zeros((4, 4))  # A^T A and A^T b, A = (2q, 1), b = |q|^2 (upper triangle, mirrored)
    r = np.zeros(4)
    row = np.ones(4)
    for i in range(n):
        for a in range(3):
            row[a] = 2.0 * (P[i, a] - c0[a])
        _add_normal_equations(M, r, row, 0.25 * (row[0] * row[0] + row[1] * row[1] + row[2] * row[2]))
    _mirror_upper(M)
    sol = np.linalg.lstsq(M, r)[0]
    R = np.sqrt(max(sol[3] + sol[0] * sol[0] + sol[1] * sol[1] + sol[2] * sol[2], 0.0))
    ss = 0.0
    for i in range(n):
        dx, dy, dz = P[i, 0] - c0[0] - sol[0], P[i, 1] - c0[1] - sol[1], P[i, 2] - c0[2] - sol[2]
        e = np.sqrt(dx * dx + dy * dy + dz * dz) - R
        ss += e * e
    return c0 + sol[:3], R, np.sqrt(ss / n)


def _normal_ratios_kernel(N):
    """The eigenvalue ratios of :func:`.classify.classify_normals` for normals ``N (n,3)`` float64:
    ``(lam1 / lam2, lam0 / lam1)`` of ``1/n sum n n^T`` (ascending eigenvalues by the closed form
    :func:`.rings._sym3`, clamped at 0; denominators at least ``1e-12``)."""
    m0, m1, m2 = np.zeros(1), np.zeros((1, 3)), np.zeros((1, 3, 3))
    for i in range(N.shape[0]):
        _add_point(m0, m1, m2, 0, N[i, 0], N[i, 1], N[i, 2])
    S = m2[0] / max(m0[0], 1.0)
    lam = np.empty(3)
    vec = np.empty(3)
    _sym3(S[0, 0], S[0, 1], S[0, 2], S[1, 1], S[1, 2], S[2, 2], lam, vec)
    l0, l1, l2 = max(lam[0], 0.0), max(lam[1], 0.0), max(lam[2], 0.0)
    return l1 / max(l2, 1e-12), l0 / max(l1, 1e-12)


def _plane_inliers_kernel(P3, tol, inv_r, n, d, rem, W):
    """Inliers of the plane ``n, d`` among ``P3 (3,N)`` (``|n.p + d| <= tol max(|n.p| inv_r, 0.2)``
    in the points' dtype, ``tol`` and ``inv_r (N,)`` in it too) and their positions in their bounding box. Returns ``pos (M,)`` (into
    ``P3``), the box row / column of each ``rr, cc (M,)`` and the box size ``h, w``."""
    N = P3.shape[1]
    n_dt = n.astype(P3.dtype)
    d_dt = np.array([d]).astype(P3.dtype)[0]
    t_dt = tol  # in the points' dtype (the caller converts once)
    lo = np.array([0.2]).astype(P3.dtype)[0]
    pos = np.empty(N, np.int64)
    M = 0
    for i in range(N):
        dot = P3[0, i] * n_dt[0] + P3[1, i] * n_dt[1] + P3[2, i] * n_dt[2]
        if abs(dot + d_dt) <= t_dt[i] * max(abs(dot) * inv_r[i], lo):
            pos[M] = i
            M += 1
    pos = pos[:M]
    rr = np.empty(M, np.int64)
    cc = np.empty(M, np.int64)
    r0, c0, r1, c1 = 1 << 62, 1 << 62, -1, -1
    for t in range(M):
        q = rem[pos[t]]
        rr[t], cc[t] = q // W, q % W
        r0, r1 = min(r0, rr[t]), max(r1, rr[t])
        c0, c1 = min(c0, cc[t]), max(c1, cc[t])
    if M == 0:
        return pos, rr, cc, 1, 1
    for t in range(M):
        rr[t] -= r0
        cc[t] -= c0
    return pos, rr, cc, r1 - r0 + 1, c1 - c0 + 1


def _largest_set_kernel(rr, cc, h, w, pos, rem, Pf, sigf):
    """The largest 4-connected set of the inliers at box positions ``rr, cc`` (``h x w`` box; the
    inliers in raster order, as ``rem`` is ascending): its pixels ``rem[pos]`` and positions, the
    float64 moments (count, sum ``(3,)``, raw second moments ``(3,3)``) of its points ``Pf (3,HW)``
    and the median (the lower middle value, as torch's) of its noise bounds ``sigf``. The sets come
    from a union-find over the inliers (the lower index is the root: a set's root is its first
    pixel in raster order); equal sizes go to the set whose first pixel comes first, as with
    OpenCV's connected components, whose labels follow that order."""
    M = pos.size
    img = np.full((h, w), -1, np.int64)
    for t in range(M):
        img[rr[t], cc[t]] = t
    par = np.arange(M)
    for t in range(M):
        r, c = rr[t], cc[t]
        for k in range(2):  # the left and the upper neighbour (earlier in raster order)
            u = img[r, c - 1] if (k == 0 and c > 0) else (img[r - 1, c] if (k == 1 and r > 0) else -1)
            if u >= 0:
                a, b = _uf_root(par, t), _uf_root(par, u)
                if a < b:
                    par[b] = a
                elif b < a:
                    par[a] = b
    cnt = np.zeros(M, np.int64)
    lp = np.empty(M, np.int64)
    for t in range(M):
        lp[t] = _uf_root(par, t)
        cnt[lp[t]] += 1
    big, bc = -1, -1
    for t in range(M):  # roots in raster order: the first of equal sizes wins
        if lp[t] == t and cnt[t] > bc:
            bc, big = cnt[t], t
    m = cnt[big] if big >= 0 else 0
    pos_sel = np.empty(m, np.int64)
    comp = np.empty(m, np.int64)
    m0, s1, s2 = np.zeros(1), np.zeros((1, 3)), np.zeros((1, 3, 3))
    sg = np.empty(m)
    j = 0
    for t in range(M):
        if lp[t] == big:
            q = rem[pos[t]]
            pos_sel[j], comp[j] = pos[t], q
            _add_point(m0, s1, s2, 0, np.float64(Pf[0, q]), np.float64(Pf[1, q]), np.float64(Pf[2, q]))
            sg[j] = sigf[q]
            j += 1
    _symmetrize(s2)
    med = np.sort(sg)[(m - 1) // 2] if m > 0 else 0.0
    return comp, pos_sel, float(m), s1[0], s2[0], med


def _centred_scatter(n, s1, s2, mu, C):
    """Centroid ``mu (3,)`` and symmetrised scatter ``C (3,3)`` (per point, about ``mu``) of count
    ``n``, sums ``s1 (3,)`` and raw second moments ``s2 (3,3)``, in place."""
    nn_ = max(n, 1e-12)
    for i in range(3):
        mu[i] = s1[i] / nn_
    for i in range(3):
        for j in range(3):
            C[i, j] = s2[i, j] / nn_ - mu[i] * mu[j]
    for i in range(3):
        for j in range(i + 1, 3):
            C[i, j] = C[j, i] = 0.5 * (C[i, j] + C[j, i])


def _plane_fit_into(n, s1, s2, eiv, nrm, mu, lam):
    """One plane of :func:`.grg.plane_from_moments` into ``nrm, mu, lam (3,)``: count ``n``, sums
    ``s1 (3,)``, raw second moments ``s2 (3,3)``; returns ``d``. The eigen solution is the closed
    form of :func:`.cells.sym3_eig` (a multiple of the identity: ``e_x``, as LAPACK), the
    errors-in-variables solve by cofactors."""
    C = np.empty((3, 3))
    _centred_scatter(n, s1, s2, mu, C)
    for i in range(3):
        C[i, i] += 1e-18
    a00, a01, a02, a11, a12, a22 = C[0, 0], C[0, 1], C[0, 2], C[1, 1], C[1, 2], C[2, 2]
    q = (a00 + a11 + a22) / 3
    if a01 == 0.0 and a02 == 0.0 and a12 == 0.0 and a00 == a11 and a11 == a22:
        lam[0], lam[1], lam[2] = q, q, q
        nrm[0], nrm[1], nrm[2] = 1.0, 0.0, 0.0
    else:
        _sym3(a00, a01, a02, a11, a12, a22, lam, nrm)
    if eiv:
        tr = a00 + a11 + a22
        b00, b11, b22 = a00 + 1e-9 * tr, a11 + 1e-9 * tr, a22 + 1e-9 * tr
        c00 = b11 * b22 - a12 * a12
        c01 = a02 * a12 - a01 * b22
        c02 = a01 * a12 - a02 * b11
        c11 = b00 * b22 - a02 * a02
        c12 = a01 * a02 - b00 * a12
        c22 = b00 * b11 - a01 * a01
        det = b00 * c00 + a01 * c01 + a02 * c02
        if det != 0.0:
            x0 = (c00 * mu[0] + c01 * mu[1] + c02 * mu[2]) / det
            x1 = (c01 * mu[0] + c11 * mu[1] + c12 * mu[2]) / det
            x2 = (c02 * mu[0] + c12 * mu[1] + c22 * mu[2]) / det
            xn = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
            if np.isfinite(xn) and xn > 0 and n >= 3:
                nrm[0], nrm[1], nrm[2] = x0 / xn, x1 / xn, x2 / xn
                qf = 0.0
                for i in range(3):
                    for j in range(3):
                        qf += nrm[i] * C[i, j] * nrm[j]
                lam[0] = qf
    if nrm[0] * mu[0] + nrm[1] * mu[1] + nrm[2] * mu[2] > 0:
        nrm[0], nrm[1], nrm[2] = -nrm[0], -nrm[1], -nrm[2]
    for i in range(3):
        lam[i] = max(lam[i], 0.0)
    return -(nrm[0] * mu[0] + nrm[1] * mu[1] + nrm[2] * mu[2])


def _plane_fit_kernel(n, s1, s2, eiv):
    """:func:`.grg.plane_from_moments` of one plane: count ``n``, sums ``s1 (3,)``, raw second
    moments ``s2 (3,3)`` -> ``normal (3,)``, ``d``, centroid ``(3,)``, eigenvalues ``(3,)``."""
    nrm, mu, lam = np.zeros(3), np.zeros(3), np.zeros(3)
    d = _plane_fit_into(n, s1, s2, eiv, nrm, mu, lam)
    return nrm, d, mu, lam


def _planes_fit_kernel(n, s1, s2, eiv):
    """:func:`.grg.plane_from_moments` compiled: ``n (R,)``, ``s1 (R,3)``, ``s2 (R,3,3)``."""
    R = n.size
    nrm, mu, lam, d = np.zeros((R, 3)), np.zeros((R, 3)), np.zeros((R, 3)), np.zeros(R)
    for r in range(R):
        d[r] = _plane_fit_into(n[r], s1[r], s2[r], eiv, nrm[r], mu[r], lam[r])
    return nrm, d, mu, lam


def _sigma_ci(mu, nrm, zk, nuk, sa, s0):
    """``noise(mu_z) * cos_incidence(nrm, mu)`` per row of ``mu``/``nrm (R,3)`` (the tensor code's
    operations: :class:`.cells.NoiseModel`, :func:`.cells.cos_incidence` with floor 0.2)."""
    R = mu.shape[0]
    z = np.empty(R)
    for r in range(R):
        z[r] = mu[r, 2]
    sg = _noise_kernel(z, zk, nuk, sa, s0, R > 4096)
    for r in range(R):
        dot = nrm[r, 0] * mu[r, 0] + nrm[r, 1] * mu[r, 1] + nrm[r, 2] * mu[r, 2]
        nr = np.sqrt(mu[r, 0] * mu[r, 0] + mu[r, 1] * mu[r, 1] + mu[r, 2] * mu[r, 2])
        if nr < 1e-12:
            nr = 1e-12
        ci = abs(dot) / nr
        if ci < 0.2:
            ci = 0.2
        sg[r] = sg[r] * ci
    return sg


def _part_fits(m0, m1, m2, zk, nuk, sa, s0):
    """The segments' own plane fits for a merge round: ``rn, rd, rmu, rlam`` of
    :func:`_planes_fit_kernel`, their RMS, and the predicted normal errors ``dn = sigma cos /
    sqrt(max(n lambda_mid, 1e-18))`` (the tensor code's operations)."""
    R = m0.size
    rn, rd, rmu, rlam = _planes_fit_kernel(m0, m1, m2, False)
    rrms = np.sqrt(rlam[:, 0])
    rsig = _sigma_ci(rmu, rn, zk, nuk, sa, s0)
    dn = np.empty(R)
    for r in range(R):
        v = m0[r] * rlam[r, 1]
        if v < 1e-18:
            v = 1e-18
        dn[r] = rsig[r] / np.sqrt(v)
    return rn, rd, rmu, rlam, rrms, dn


def _union_fits(m0, m1, m2, E0, E1, zk, nuk, sa, s0):
    """Plane fits of the unions of the edges' two parts (summed moments): ``nrm, d, mu, lam``, the
    RMS and the noise bound ``sigma cos``."""
    E = E0.size
    um0 = np.empty(E)
    um1 = np.empty((E, 3))
    um2 = np.empty((E, 3, 3))
    for e in range(E):
        a, b = E0[e], E1[e]
        um0[e] = m0[a] + m0[b]
        for i in range(3):
            um1[e, i] = m1[a, i] + m1[b, i]
            for j in range(3):
                um2[e, i, j] = m2[a, i, j] + m2[b, i, j]
    nrm, d, mu, lam = _planes_fit_kernel(um0, um1, um2, False)
    return nrm, d, mu, lam, np.sqrt(lam[:, 0]), _sigma_ci(mu, nrm, zk, nuk, sa, s0)


def _component_sums(comp, nc, m0, m1, m2, rrms, rlam):
    """Per component of the accepted edges, in node order (as ``index_add_`` /
    ``scatter_reduce_``): summed moments ``c0, c1, c2``, the worst part RMS (at least 0), the size,
    the parts' residual sums ``sum n lambda_min`` and the largest part's count (at least 0)."""
    R = m0.size
    c0 = np.zeros(nc)
    c1 = np.zeros((nc, 3))
    c2 = np.zeros((nc, 3, 3))
    cworst = np.zeros(nc)
    crss = np.zeros(nc)
    cmax = np.zeros(nc)
    csize = np.zeros(nc, np.int64)
    for r in range(R):
        k = comp[r]
        c0[k] += m0[r]
        for i in range(3):
            c1[k, i] += m1[r, i]
            for j in range(3):
                c2[k, i, j] += m2[r, i, j]
        if rrms[r] > cworst[k]:
            cworst[k] = rrms[r]
        crss[k] += m0[r] * rlam[r, 0]
        if m0[r] > cmax[k]:
            cmax[k] = m0[r]
        csize[k] += 1
    return c0, c1, c2, cworst, csize, crss, cmax


def _merge_scores(rms, sig, k_rms):
    """``rms / max(k_rms sig, 1e-12)`` per edge: the union's RMS in noise bounds (lower is better)."""
    out = np.empty(rms.size)
    for e in range(rms.size):
        den = k_rms * sig[e]
        if den < 1e-12:
            den = 1e-12
        out[e] = rms[e] / den
    return out


def _keep_mutual_best(acc, E0, E1, comp, cok, csize, score, R):
    """In the components that are not one plane as a whole (``~cok`` with more than one part), keep
    only the accepted edges that are the best-scoring accepted edge of both their nodes (in place;
    :func:`.graph._mutual_best`)."""
    E = E0.size
    inf = np.inf
    best = np.full(R, inf)
    sc = np.full(E, inf)
    for e in range(E):
        k = comp[E0[e]]
        if acc[e] and (not cok[k]) and csize[k] > 1:
            sc[e] = score[e]
    for e in range(E):
        if sc[e] < best[E0[e]]:
            best[E0[e]] = sc[e]
    for e in range(E):
        if sc[e] < best[E1[e]]:
            best[E1[e]] = sc[e]
    for e in range(E):
        k = comp[E0[e]]
        if (not cok[k]) and csize[k] > 1:
            acc[e] = sc[e] <= best[E0[e]] and sc[e] <= best[E1[e]] and np.isfinite(sc[e])


def _chain_test(acc, E0, E1, R, m0, m1, m2, rrms, rlam, score, zk, nuk, sa, s0, k_rms, k_merge, k_px, final):
    """The components of the accepted edges ``acc`` (updated in place) and which of them are one
    plane as a whole: the union within ``k_rms`` noise or not much worse than its worst part
    (``k_merge``); with ``final`` (:func:`.graph.merge_segments`) only components of two or more
    parts, which also pass by the offset test over their parts. When some fail, only the mutually
    best pairs are kept in those and the test runs once more. Returns ``nc, comp, cok`` and the
    components' moments ``c0, c1, c2`` and plane fits ``cn, cd, cmu, clam``."""
    for attempt in range(2):
        nc, comp = _edge_components_kernel(E0[acc], E1[acc], R)
        c0, c1, c2, cworst, csize, crss, cmax = _component_sums(comp, nc, m0, m1, m2, rrms, rlam)
        cn_, cd_, cmu_, clam = _planes_fit_kernel(c0, c1, c2, False)
        csig = _sigma_ci(cmu_, cn_, zk, nuk, sa, s0)
        cok = np.empty(nc, np.bool_)
        all_ok = True
        all_single = True
        for k in range(nc):
            crms = np.sqrt(clam[k, 0])
            ks = k_rms * csig[k]
            ok = crms <= max(ks, k_merge * min(cworst[k], ks))
            if final:
                ne = (c0[k] - cmax[k]) * cmax[k] / max(c0[k], 1e-12)
                if ne < 1e-12:
                    ne = 1e-12
                kpc = k_px * csig[k]
                ok = (csize[k] > 1) and (ok or (((c0[k] * clam[k, 0] - crss[k]) / ne <= kpc * kpc)
                                                and (crms <= k_merge * min(cworst[k], (2 * k_rms) * csig[k]))))
                all_single = all_single and csize[k] <= 1
            cok[k] = ok
            all_ok = all_ok and ok
        if all_ok or (final and all_single) or attempt == 1:
            return nc, comp, cok, c0, c1, c2, cn_, cd_, cmu_, clam
        # in the components that are not one plane as a whole, only the mutually best pairs
        _keep_mutual_best(acc, E0, E1, comp, cok, csize, score, R)
    raise RuntimeError("unreachable")


def _cell_merge_kernel(Lc, n, s1, s2, cmu, sgc, pa, pb, zk, nuk, sa, s0, alpha_th, k_rms, k_merge, k_px, s_th, max_rounds):
    """:func:`.graph.merge_cell_regions` compiled: the same rounds, tests and relabelling on the
    flat block labels ``Lc (M,)`` (a relabelled copy is returned), block moments ``n (M,)``,
    ``s1 (M,3)``, ``s2 (M,9)``, block centroids ``cmu (M,3)``, noise bounds ``sgc (M,)``, the
    initial border block pairs ``pa``/``pb``, the noise model's bins and the thresholds."""
    L = Lc.copy()
    c2deg = 2.0 * np.pi / 180.0
    cos_a = np.cos(alpha_th)
    for _ in range(max_rounds):
        R = 0
        for i in range(L.size):
            if L[i] + 1 > R:
                R = L[i] + 1
        if R < 2:
            break
        P = 0
        for j in range(pa.size):  # the pairs still between two regions (in order)
            if L[pa[j]] != L[pb[j]]:
                pa[P] = pa[j]
                pb[P] = pb[j]
                P += 1
        pa = pa[:P].copy()
        pb = pb[:P].copy()
        if P == 0:
            break
        key = np.empty(P, np.int64)
        for j in range(P):
            la, lb = L[pa[j]], L[pb[j]]
            key[j] = min(la, lb) * R + max(la, lb)
        uk = np.unique(key)
        inv = np.searchsorted(uk, key)
        E = uk.size
        cnt = np.zeros(E)
        for j in range(P):
            cnt[inv[j]] += 1.0
        E0 = uk // R
        E1 = uk % R
        m0, m1, m2 = _region_moments_kernel(L, n, s1, s2, R)
        m2 = m2.reshape(R, 3, 3)
        rn, _rd, rmu, rlam, rrms, dn = _part_fits(m0, m1, m2, zk, nuk, sa, s0)
        nrm, d, mu, lam, rms, sig = _union_fits(m0, m1, m2, E0, E1, zk, nuk, sa, s0)
        acc = np.zeros(E, np.bool_)
        for e in range(E):
            a, b = E0[e], E1[e]
            th = 3.0 * np.sqrt(dn[a] * dn[a] + dn[b] * dn[b]) + c2deg
            if th > alpha_th:
                th = alpha_th
            cs = rn[a, 0] * rn[b, 0] + rn[a, 1] * rn[b, 1] + rn[a, 2] * rn[b, 2]
            normal_ok = cs >= np.cos(th)
            worse = min(max(rrms[a], rrms[b]), k_rms * sig[e])
            plane_ok = rms[e] <= max(k_rms * sig[e], k_merge * worse)
            normal_ok = normal_ok or ((rms[e] <= k_rms * sig[e]) and (abs(cs) >= cos_a))
            acc[e] = plane_ok and normal_ok
        smooth = np.zeros(E)
        for j in range(P):
            e = inv[j]
            qa, qb = pa[j], pb[j]
            tol_a = k_px * max(sgc[qa], rms[e])
            tol_b = k_px * max(sgc[qb], rms[e])
            ra = abs(cmu[qa, 0] * nrm[e, 0] + cmu[qa, 1] * nrm[e, 1] + cmu[qa, 2] * nrm[e, 2] + d[e]) <= tol_a
            rb = abs(cmu[qb, 0] * nrm[e, 0] + cmu[qb, 1] * nrm[e, 1] + cmu[qb, 2] * nrm[e, 2] + d[e]) <= tol_b
            if ra and rb:
                smooth[e] += 1.0
        any_acc = False
        for e in range(E):
            acc[e] = acc[e] and (smooth[e] / cnt[e] > s_th)
            any_acc = any_acc or acc[e]
        if not any_acc:
            break
        nc, comp, cok, _, _, _, _, _, _, _ = _chain_test(acc, E0, E1, R, m0, m1, m2, rrms, rlam, _merge_scores(rms, sig, k_rms),
                                                         zk, nuk, sa, s0, k_rms, k_merge, k_px, False)
        any_ok = False
        all_ok = True
        for k in range(nc):
            any_ok = any_ok or cok[k]
            all_ok = all_ok and cok[k]
        if not all_ok:
            if not any_ok:
                break
            # keep the good components' merges; regions of bad components keep their own id
            newid = np.empty(R, np.int64)
            for r in range(R):
                newid[r] = comp[r] if cok[comp[r]] else nc + r
            comp = np.searchsorted(np.unique(newid), newid)
        for i in range(L.size):
            if L[i] >= 0:
                L[i] = comp[L[i]]
    return L


def _final_merge_kernel(pa, pb, inv_o, O0, O1, cnt_o, P, L, sg, m0, m1, m2, mn, md, mo, ms, zk, nuk, sa, s0, alpha_th,
                        k_rms, k_merge, k_px, kp_dt, s_th, k_step, inner, max_rounds):
    """The rounds of :func:`.graph.merge_segments` compiled: border pixel pairs ``pa``/``pb`` of the
    original edges ``inv_o`` (``O0``/``O1`` the edges' segments, ``cnt_o`` their pair counts),
    points ``P (3,N)``, labels ``L (N,)`` and noise bounds ``sg (N,)`` in the points' dtype, the
    model table's moment sums ``m0 (R,)`` (a copy), ``m1 (R,3)``, ``m2 (R,3,3)`` and planes ``mn``,
    ``md``, ``mo``, ``ms`` (updated in place, as the tensor code does), the noise model's bins and
    the thresholds (``kp_dt`` = ``k_px`` in the points' dtype). Returns the id map ``lut (R,)``."""
    R = m0.size
    lut = np.arange(R)
    c2deg = 2.0 * np.pi / 180.0
    cos_a = np.cos(alpha_th)
    EO = O0.size
    for _ in range(max_rounds):
        key = np.empty(EO, np.int64)
        n_live = 0
        for e in range(EO):
            a, b = lut[O0[e]], lut[O1[e]]
            if a != b:
                key[e] = min(a, b) * R + max(a, b)
                n_live += 1
            else:
                key[e] = -1
        if n_live == 0:
            break
        uk_all = np.unique(key)
        uk = uk_all[1:] if uk_all[0] < 0 else uk_all
        E = uk.size
        inv_e = np.full(EO, -1, np.int64)
        cnt = np.zeros(E, np.int64)
        for e in range(EO):
            if key[e] >= 0:
                inv_e[e] = np.searchsorted(uk, key[e])
                cnt[inv_e[e]] += cnt_o[e]
        E0 = uk // R
        E1 = uk % R
        rn, rd, rmu, rlam, rrms, dn = _part_fits(m0, m1, m2, zk, nuk, sa, s0)
        nrm, d, mu, lam, rms, usig = _union_fits(m0, m1, m2, E0, E1, zk, nuk, sa, s0)
        ep = np.zeros(E, np.bool_)
        any_ep = False
        for e in range(E):
            a, b = E0[e], E1[e]
            th = 3.0 * np.sqrt(dn[a] * dn[a] + dn[b] * dn[b]) + c2deg
            if th > alpha_th:
                th = alpha_th
            cs = abs(rn[a, 0] * rn[b, 0] + rn[a, 1] * rn[b, 1] + rn[a, 2] * rn[b, 2])
            normal_ok = cs >= np.cos(th)
            ks = k_rms * usig[e]
            rw = max(rrms[a], rrms[b])
            worse = min(rw, ks)
            plane_ok = rms[e] <= max(ks, k_merge * worse)
            na, nb = m0[a], m0[b]
            den = na * nb / max(na + nb, 1e-12)
            if den < 1e-12:
                den = 1e-12
            extra = ((na + nb) * lam[e, 0] - na * rlam[a, 0] - nb * rlam[b, 0]) / den
            kpu = k_px * usig[e]
            offset_ok = (extra <= kpu * kpu) and (rms[e] <= k_merge * min(rw, (2 * k_rms) * usig[e]))
            plane_ok = plane_ok or offset_ok
            normal_ok = normal_ok or (plane_ok and cs >= cos_a)
            ep[e] = (m0[a] > 0) and (m0[b] > 0) and plane_ok and normal_ok
            any_ep = any_ep or ep[e]
        if not any_ep:
            break
        e_o = np.full(EO, -1, np.int64)
        for e in range(EO):
            if inv_e[e] >= 0 and ep[inv_e[e]]:
                e_o[e] = inv_e[e]
        inv = np.empty(pa.size, np.int64)
        for j in range(pa.size):
            inv[j] = e_o[inv_o[j]]
        nt = nrm.astype(P.dtype)
        dt_ = d.astype(P.dtype)
        smooth = _smooth_pairs_kernel(pa, pb, inv, P, L, sg, nt, dt_, rms.astype(P.dtype), kp_dt, inner, E)
        acc = np.zeros(E, np.bool_)
        any_acc = False
        for e in range(E):
            acc[e] = ep[e] and (smooth[e] / np.float64(cnt[e]) > s_th)
            any_acc = any_acc or acc[e]
        if k_step > 0 and any_acc:  # parallel faces a step apart stay apart (graph.border_step)
            s_hl, c_hl, s_lh, c_lh = _border_step_kernel(P, L, lut, pa, pb, inv, E, rn.astype(P.dtype), rd.astype(P.dtype), max(1, inner))
            any_acc = False
            for e in range(E):
                x = s_hl[e] / max(c_hl[e], 1.0)
                y = s_lh[e] / max(c_lh[e], 1.0)
                tol = k_step * max(usig[e], max(rrms[E0[e]], rrms[E1[e]]))
                if (x * y < 0) and (abs(x - y) * 0.5 > tol):
                    acc[e] = False
                any_acc = any_acc or acc[e]
        if not any_acc:
            break
        nc, comp, cok, c0, c1, c2, cn_, cd_, cmu_, clam = _chain_test(acc, E0, E1, R, m0, m1, m2, rrms, rlam,
                                                                      _merge_scores(rms, usig, k_rms), zk, nuk, sa, s0,
                                                                      k_rms, k_merge, k_px, True)
        any_ok = False
        for k in range(nc):
            any_ok = any_ok or cok[k]
        if not any_ok:
            break
        rep = np.full(nc, R, np.int64)
        for r in range(R):
            if r < rep[comp[r]]:
                rep[comp[r]] = r
        target = np.empty(R, np.int64)
        for r in range(R):
            target[r] = rep[comp[r]] if cok[comp[r]] else r
        for k in range(nc):
            if cok[k]:
                t = rep[k]
                m0[t] = c0[k]
                for i in range(3):
                    m1[t, i] = c1[k, i]
                    mn[t, i] = cn_[k, i]
                    mo[t, i] = cmu_[k, i]
                    for j in range(3):
                        m2[t, i, j] = c2[k, i, j]
                md[t] = cd_[k]
                ms[t] = np.sqrt(clam[k, 0])
        for r in range(R):
            if target[r] != r:
                m0[r] = 0.0  # merged away: unused
        for r in range(R):
            lut[r] = target[lut[r]]
    return lut



def _lower_solve3(Lc, B):
    """``Lc^-1 B`` for a lower-triangular ``Lc (3,3)`` and ``B (3,3)`` (forward substitution,
    column by column)."""
    X = np.zeros((3, 3))
    for c in range(3):
        for i in range(3):
            w = B[i, c]
            for k in range(i):
                w -= Lc[i, k] * X[k, c]
            X[i, c] = w / Lc[i, i]
    return X


def _cov_plane_into(C, cen, S, has_s, nrm, lam_out):
    """:func:`.describe._planes_from_cov` of one plane: scatter ``C (3,3)`` (symmetric), centroid
    ``cen (3,)``, noise scatter ``S (3,3)`` (``has_s``: errors-in-variables, else PCA) -> normal into
    ``nrm (3,)`` towards the camera and the eigenvalues of ``C`` (ascending) into ``lam_out (3,)``;
    returns ``d``. LAPACK ``eigh`` as torch; the Cholesky factor and the triangular solves of the
    3x3 generalised problem by hand."""
    lam, vec = np.linalg.eigh(C)
    for i in range(3):
        nrm[i] = vec[i, 0]
        lam_out[i] = lam[i]
    if has_s and S[0, 0] + S[1, 1] + S[2, 2] > 0:
        tr = C[0, 0] + C[1, 1] + C[2, 2]
        A = C.copy()
        e = 1e-12 * max(tr, 1e-30)
        for i in range(3):
            A[i, i] += e
        Lc = np.zeros((3, 3))
        ok = True
        for j in range(3):  # A = Lc Lc^T
            v = A[j, j]
            for k in range(j):
                v -= Lc[j, k] * Lc[j, k]
            if not v > 0:
                ok = False
                break
            Lc[j, j] = np.sqrt(v)
            for i in range(j + 1, 3):
                w = A[i, j]
                for k in range(j):
                    w -= Lc[i, k] * Lc[j, k]
                Lc[i, j] = w / Lc[j, j]
        if ok:
            M = _lower_solve3(Lc, _lower_solve3(Lc, S).T.copy())  # Lc^-1 S Lc^-T
            for i in range(3):
                for j in range(i + 1, 3):
                    M[i, j] = M[j, i] = 0.5 * (M[i, j] + M[j, i])
            wv = np.linalg.eigh(M)[1][:, 2]
            v = np.zeros(3)  # Lc^-T w (back substitution)
            for i in range(2, -1, -1):
                w = wv[i]
                for k in range(i + 1, 3):
                    w -= Lc[k, i] * v[k]
                v[i] = w / Lc[i, i]
            vn = max(np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]), 1e-300)
            for i in range(3):
                nrm[i] = v[i] / vn
    if nrm[0] * cen[0] + nrm[1] * cen[1] + nrm[2] * cen[2] > 0:
        for i in range(3):
            nrm[i] = -nrm[i]
    return -(nrm[0] * cen[0] + nrm[1] * cen[1] + nrm[2] * cen[2])


def _strip_steps_kernel(Xd, sz, inv_r, start, cnt, nj, dj, St, has_s, keep, iters):
    """The concentration steps of :func:`.describe._strip_planes`, strip by strip: strip ``j`` holds
    the points ``Xd[:, start[j]:start[j] + cnt[j]]`` (float64, noise bounds ``sz``, inverse ranges
    ``inv_r``), its plane ``nj[j], dj[j]`` (updated in place). Up to ``iters`` times: keep the
    ``ceil(keep cnt)`` (>= 3) points with the smallest ``|n.x + d| / (sigma max(|n.x| / |x|, 0.2))``
    (ties at the threshold kept), stop when the set repeats, else refit the plane to the kept points
    (:func:`_cov_plane_into`, with the noise scatter ``St[j]`` when ``has_s``)."""
    m = cnt.size
    nrm = np.zeros(3)
    lam_j = np.zeros(3)
    cen = np.zeros(3)
    C = np.zeros((3, 3))
    for j in range(m):
        a, c = start[j], cnt[j]
        kk = min(c, max(3, int(np.ceil(keep * c))))
        q = np.empty(c)
        kept = np.zeros(c, np.bool_)
        new = np.zeros(c, np.bool_)
        for it in range(iters):
            n0, n1, n2, d0 = nj[j, 0], nj[j, 1], nj[j, 2], dj[j]
            for i in range(c):
                x0, x1, x2 = Xd[0, a + i], Xd[1, a + i], Xd[2, a + i]
                dot = n0 * x0 + n1 * x1 + n2 * x2
                q[i] = abs(dot + d0) / (sz[a + i] * max(abs(dot) * inv_r[a + i], 0.2))
            thr = np.partition(q, kk - 1)[kk - 1]
            same = it > 0
            for i in range(c):
                new[i] = q[i] <= thr
                if new[i] != kept[i]:
                    same = False
            if same:
                break
            kept[:] = new
            m0 = 0.0
            s1 = np.zeros(3)
            s2 = np.zeros((3, 3))
            for i in range(c):
                if kept[i]:
                    m0 += 1.0
                    for u in range(3):
                        s1[u] += Xd[u, a + i]
                        for v in range(3):
                            s2[u, v] += Xd[u, a + i] * Xd[v, a + i]
            _centred_scatter(m0, s1, s2, cen, C)
            dj[j] = _cov_plane_into(C, cen, St[j], has_s, nrm, lam_j)
            for u in range(3):
                nj[j, u] = nrm[u]


def _cov_planes_kernel(C, cen, S, has_s):
    """:func:`.describe._planes_from_cov` of ``P`` planes (:func:`_cov_plane_into` each): scatters
    ``C (P,3,3)``, centroids ``cen (P,3)``, noise scatters ``S (P,3,3)`` (used when ``has_s``), all
    float64. Returns ``n (P,3)``, ``d (P,)``, the eigenvalues of ``C`` ``(P,3)`` ascending."""
    P = C.shape[0]
    n = np.zeros((P, 3))
    d = np.zeros(P)
    lam = np.zeros((P, 3))
    for p in range(P):  # (row views: _cov_plane_into reads C, cen, S and writes n[p], lam[p])
        d[p] = _cov_plane_into(C[p], cen[p], S[p], has_s, n[p], lam[p])
    return n, d, lam


jit_all(globals(), ("_add_normal_equations", "_mirror_upper", "_plane_hyp_kernel", "_ransac_points_kernel", "_drop_kernel", "_ransac_round_kernel", "_sphere_fit_kernel", "_normal_ratios_kernel", "_plane_inliers_kernel", "_largest_set_kernel", "_centred_scatter", "_plane_fit_into", "_plane_fit_kernel",
                    "_planes_fit_kernel", "_sigma_ci", "_part_fits", "_union_fits", "_component_sums", "_merge_scores", "_keep_mutual_best", "_chain_test",
                    "_cell_merge_kernel", "_final_merge_kernel", "_lower_solve3", "_cov_plane_into", "_strip_steps_kernel",
                    "_cov_planes_kernel"))
