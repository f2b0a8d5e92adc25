"""Segment description (6.56-6.59): class, pixel count, centroid, plane ``n, d`` / cylinder axis,
origin, radius, height range, contour polygon with holes, dominant colour (HSV hue histogram).

Speed (issue #5): with more than ``_FEW`` labels the pixels are sorted by label once (NumPy's
stable sort is a radix sort for 8/16-bit keys) and gathered in one ``index_select``, per segment
only views of that buffer are used; with a few labels each is gathered by its mask
(``np.flatnonzero``, the mask is needed for its contour anyway), which is cheaper than the sort. The plane eigen-decompositions run as one batched ``eigh`` (without gradients on the CPU the
plane fits, the trimmed refits included, run compiled in float64: :func:`_planes_from_cov`), all plane contours are lifted in
one ray-plane intersection, and the colour histograms of all segments are one ``bincount`` over
``(segment, hue bin)``. Bounding boxes come from OpenCV (``boundingRect`` of the label mask).
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from ..types import Segment, SurfaceClass
from .contours import label_polygons, mask_polygons, lift_cylinder, lift_plane, lift_points

__all__ = ["describe_frame", "dominant_color", "dominant_colors", "rgb_to_hsv"]

_CLS = {0: SurfaceClass.PLANE, 1: SurfaceClass.CYLINDER, 5: SurfaceClass.OTHER}
#: plane fits without gradients compiled on the CPU (:func:`_planes_from_cov`; False: torch throughout)
_COMPILED_FITS = True
_FEW = 16  # (break-even ~18-20 labels, measured) up to this many labels each is gathered by its mask (np.flatnonzero) instead of one sort


def rgb_to_hsv(rgb: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """HSV of ``rgb (3,...)`` in ``[0,1]``: hue in ``[0,1)`` (0 for grey), saturation, value, each
    ``(...)``. On the CPU OpenCV's ``cvtColor`` converts 2-D images (float32), else torch ops."""
    if rgb.device.type == "cpu" and rgb.dim() == 3 and rgb.shape[1] * rgb.shape[2] > 0:
        hsv = torch.from_numpy(_hsv_np(rgb))  # (H,W,3), H in degrees
        h = (hsv[..., 0].to(rgb.dtype) / 360.0).clamp(0, 1 - 1e-7)
        return h, hsv[..., 1].to(rgb.dtype), hsv[..., 2].to(rgb.dtype)
    r, g, b = rgb[0], rgb[1], rgb[2]
    mx = torch.maximum(torch.maximum(r, g), b)
    mn = torch.minimum(torch.minimum(r, g), b)
    c = mx - mn
    safe = torch.where(c > 0, c, torch.ones_like(c))
    h = torch.where(mx == r, ((g - b) / safe) % 6, torch.where(mx == g, (b - r) / safe + 2, (r - g) / safe + 4)) / 6.0
    h = torch.where(c > 0, h, torch.zeros_like(h))
    s = torch.where(mx > 0, c / torch.where(mx > 0, mx, torch.ones_like(mx)), torch.zeros_like(mx))
    return h, s, mx


def _hsv_np(rgb: Tensor) -> np.ndarray:
    """OpenCV HSV ``(H,W,3)`` float32 (hue in degrees) of a CPU ``rgb (3,H,W)``."""
    import cv2

    c = rgb.detach().to(torch.float32).contiguous().numpy()
    return cv2.cvtColor(cv2.merge([c[0], c[1], c[2]]), cv2.COLOR_RGB2HSV)


def _hsv_to_rgb(H: Tensor, S: Tensor, V: Tensor) -> Tensor:
    """``(K,)`` HSV -> ``(K,3)`` RGB."""
    h6 = H * 6
    fl = torch.floor(h6)
    i = fl.long() % 6
    f = h6 - fl
    p, q, t = V * (1 - S), V * (1 - f * S), V * (1 - (1 - f) * S)
    tab = torch.stack([torch.stack([V, t, p], -1), torch.stack([q, V, p], -1), torch.stack([p, V, t], -1),
                       torch.stack([p, q, V], -1), torch.stack([t, p, V], -1), torch.stack([V, p, q], -1)], 1)  # (K,6,3)
    return tab[torch.arange(H.shape[0], device=H.device), i]


def dominant_colors(rgb: Tensor, seg: Tensor, n_seg: int, n_bins: int = 18, counts: Tensor | None = None,
                    hsv: tuple[Tensor, Tensor, Tensor] | None = None) -> Tensor:
    """Dominant colour of every segment at once.

    Args:
        rgb: ``(3,N)`` colours in ``[0,1]`` of the labelled pixels.
        seg: ``(N,)`` long segment index in ``[0, n_seg)``.
        n_seg: number of segments; n_bins: hue histogram bins; counts: optional ``(n_seg,)``
            pixel counts of the segments (else counted here); hsv: optional precomputed
            :func:`rgb_to_hsv` of ``rgb`` (``rgb`` is then only used for its dtype).
    Returns:
        ``(n_seg,3)`` RGB: per segment the most populated hue bin (first on ties), the mean
        saturation of that bin's pixels and the mean value of all its pixels. Rows of empty
        segments are 0. Detached (a histogram mode has no useful gradient).
    """
    rgb = rgb.detach()
    h, s, v = rgb_to_hsv(rgb) if hsv is None else hsv
    bins = (h * n_bins).long().clamp(0, n_bins - 1)
    flat = seg * n_bins + bins
    cnt = torch.bincount(flat, minlength=n_seg * n_bins).view(n_seg, n_bins)
    kb = cnt.argmax(1)
    s_sum = torch.bincount(flat, weights=s, minlength=n_seg * n_bins).view(n_seg, n_bins)
    n_k = cnt.gather(1, kb[:, None])[:, 0]
    Sm = s_sum.gather(1, kb[:, None])[:, 0] / n_k.clamp_min(1)
    n_all = torch.bincount(seg, minlength=n_seg) if counts is None else counts
    Vm = torch.bincount(seg, weights=v, minlength=n_seg) / n_all.clamp_min(1)
    Hc = (kb.to(Sm.dtype) + 0.5) / n_bins
    return _hsv_to_rgb(Hc, Sm, Vm).to(rgb.dtype)


def _dominant_colors_image(color: Tensor, key: np.ndarray, S: int, cnts: np.ndarray, n_bins: int = 18) -> Tensor:
    """:func:`dominant_colors` of all labels of a CPU image ``color (3,H,W)`` at once; ``key (H*W,)``
    = label + 1 (0 unlabelled), ``cnts (S+1,)`` its histogram. Returns ``(S,3)``."""
    from . import rings as _rk

    hsv = _hsv_np(color).reshape(-1, 3)
    if _rk.available():  # the three histograms in one compiled pass over the labelled pixels
        cnt, s_sum, v_sum = _rk.hue_histograms_numba(key, hsv, S, n_bins)
        cnt, s_sum, v_sum = cnt[1:], s_sum[1:], v_sum[1:]
    else:
        s, v = hsv[:, 1], hsv[:, 2]
        bins = np.minimum((hsv[:, 0] * (n_bins / 360.0)).astype(np.int64), n_bins - 1)
        flat = key.astype(np.int64) * n_bins + bins
        nb = (S + 1) * n_bins
        cnt = np.bincount(flat, minlength=nb).reshape(S + 1, n_bins)[1:]
        s_sum = np.bincount(flat, weights=s, minlength=nb).reshape(S + 1, n_bins)[1:]
        v_sum = np.bincount(key, weights=v, minlength=S + 1)[1:]
    kb = cnt.argmax(1)
    rows = np.arange(S)
    Sm = s_sum[rows, kb] / np.maximum(cnt[rows, kb], 1)
    Vm = v_sum / np.maximum(np.asarray(cnts[1:]), 1)
    f = lambda a: torch.from_numpy(np.asarray(a, np.float64))  # noqa: E731
    return _hsv_to_rgb(f((kb + 0.5) / n_bins), f(Sm), f(Vm)).to(device=color.device, dtype=color.dtype)


def dominant_color(rgb: Tensor, n_bins: int = 18) -> Tensor:
    """Dominant colour of ``rgb (N,3)`` in ``[0,1]``: the most populated hue bin, the mean
    saturation of that bin, the mean value of all pixels, converted back to RGB ``(3,)``."""
    seg = torch.zeros(rgb.shape[0], dtype=torch.long, device=rgb.device)
    return dominant_colors(rgb.T, seg, 1, n_bins)[0]


def _plane_pca3(pts3: Tensor, cen: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Plane ``n . x + d = 0`` by PCA of ``pts3 (3,N)`` with centroid ``cen (3,)``; normal towards
    the camera; returns ``n (3,)``, ``d ()``, eigenvalues ``(3,)`` ascending. Differentiable."""
    n, d, lam = _planes_from_cov(_cov3(pts3, cen)[None], cen[None])
    return n[0], d[0], lam[0]


def _cov3(pts3: Tensor, cen: Tensor) -> Tensor:
    """Scatter ``(3,3)`` of ``pts3 (3,N)`` about ``cen (3,)`` (one BLAS product)."""
    D = pts3 - cen[:, None]
    return D @ D.T / pts3.shape[1]


def _planes_from_cov(C: Tensor, cen: Tensor, S: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Batched plane fits from scatters ``C (P,3,3)`` and centroids ``cen (P,3)``: normals ``(P,3)``
    towards the camera, ``d (P,)``, eigenvalues of ``C`` ``(P,3)`` ascending. Differentiable.

    Without ``S`` the normal is the smallest-eigenvalue eigenvector of ``C`` (PCA). With the
    expected noise scatter ``S (P,3,3)`` (``mean sigma_i^2 r_i r_i^T``, ``r_i = p_i / z_i``: depth noise
    moves a point along its ray) it is the errors-in-variables plane: the ``n`` minimising
    ``n^T C n / n^T S n`` (the residual variance in units of the noise it should have, a generalised
    eigenproblem ``C n = t S n``, smallest ``t``). It does not depend on the scale of ``S`` (a
    miscalibrated noise level changes nothing) and removes the tilt of PCA normals towards the
    narrow direction of strips that are only a few noise widths wide.

    Without gradients on the CPU (numba) the same steps run compiled in float64
    (:func:`.fits_jit._cov_planes_kernel`; the results in ``C``'s dtype): a batch of small
    ``linalg`` calls costs more in torch's dispatch than in the arithmetic."""
    if (_COMPILED_FITS and C.device.type == "cpu" and C.shape[0] and not (C.requires_grad or cen.requires_grad
                                                                            or (S is not None and S.requires_grad))):
        from . import fits_jit

        if fits_jit.available():
            f64 = lambda t: np.ascontiguousarray(t.detach().numpy(), dtype=np.float64)  # noqa: E731
            n, d, lam = fits_jit._cov_planes_kernel(f64(C), f64(cen), f64(S) if S is not None else np.zeros((C.shape[0], 3, 3)),
                                                    S is not None)
            return (torch.from_numpy(n).to(C.dtype), torch.from_numpy(d).to(C.dtype), torch.from_numpy(lam).to(C.dtype))
    lam, vec = torch.linalg.eigh(C)
    n = vec[..., 0]
    if S is not None:
        # smallest t of C n = t S n  <=>  largest eigenvalue of L^-1 S L^-T with C = L L^T
        tr = torch.diagonal(C, dim1=-2, dim2=-1).sum(-1)
        A = C + (1e-12 * tr.clamp_min(1e-30))[:, None, None] * torch.eye(3, dtype=C.dtype, device=C.device)
        Lc, info = torch.linalg.cholesky_ex(A)
        okc = (info == 0) & (torch.diagonal(S, dim1=-2, dim2=-1).sum(-1) > 0)
        if bool(okc.any()):
            Lc = torch.where(okc[:, None, None], Lc, torch.eye(3, dtype=C.dtype, device=C.device))
            X = torch.linalg.solve_triangular(Lc, S, upper=False)  # L^-1 S
            M = torch.linalg.solve_triangular(Lc, X.transpose(-1, -2), upper=False)  # L^-1 S L^-T
            M = 0.5 * (M + M.transpose(-1, -2))
            w = torch.linalg.eigh(M)[1][..., -1]
            v = torch.linalg.solve_triangular(Lc.transpose(-1, -2), w[..., None], upper=True)[..., 0]  # L^-T w
            v = v / torch.linalg.vector_norm(v, dim=-1, keepdim=True).clamp_min(1e-300)
            n = torch.where(okc[:, None], v, n)
    n = torch.where(((n * cen).sum(-1) > 0)[:, None], -n, n)
    return n, -(n * cen).sum(-1), lam


def _trimmed_planes(X: Tensor, lo: np.ndarray, hi: np.ndarray, C: Tensor, cen: Tensor, S: Tensor | None, n: Tensor,
                    d: Tensor, noise, k: float, iters: int = 2) -> tuple[Tensor, Tensor]:
    """Plane fits of ``P`` segments without the pixels far off their plane (a trimmed fit).

    ``X (3,M)`` points (metres, may carry gradients), segment ``j`` holding ``X[:, lo[j]:hi[j]]``;
    ``C (P,3,3)`` / ``cen (P,3)`` their scatters and centroids, ``S`` the noise scatters of
    :func:`_planes_from_cov`, ``n (P,3)``, ``d (P,)`` their fits, ``noise`` the depth-noise bound
    ``sigma(z)`` (m; a :class:`.cells.NoiseModel` or a callable). ``iters`` times: pixels farther
    than ``k max(sigma cos, rms)`` from the current plane (``rms = sqrt(n^T C n)`` of the current
    inliers, ``cos`` the incidence cosine, >= 0.2; the segmentation's own pixel tolerance with
    ``k = k_px``) are left out and the plane is refitted from the rest: the outliers' moments are
    subtracted from ``C`` (the inlier set is detached, the fit stays differentiable; ``S`` is kept).
    A border band of a neighbouring face or a few floor pixels at a leg's foot, a few per cent of a
    narrow strip's pixels, tilt its plane by tenths of a radian. Returns ``n (P,3)``, ``d (P,)``;
    segments left with fewer than 3 inliers keep their plain fit."""
    P = int(cen.shape[0])
    if P == 0 or X.shape[1] == 0:
        return n, d
    dev, dt = C.device, C.dtype
    from . import rings as _rk

    if (_COMPILED_FITS and dev.type == "cpu" and _rk.available()
            and not any(t is not None and t.requires_grad for t in (X, C, cen, S, n, d))):
        return _trimmed_planes_np(X, lo, hi, C, cen, S, n, d, noise, k, iters)
    Xn = X.detach().cpu().numpy()
    Nf = torch.as_tensor(hi - lo, dtype=dt, device=dev)
    Cin, out, act = C, None, np.arange(P)
    for _ in range(iters):
        nd = n.detach()
        rms = torch.einsum("pi,pij,pj->p", nd, Cin.detach(), nd).clamp_min(0).sqrt()
        out = _update_outliers(out, Xn, noise, lo, hi, act, nd.cpu().numpy(), d.detach().cpu().numpy(), rms.cpu().numpy(), k)
        io = np.flatnonzero(out)
        if io.size == 0:
            break
        so = torch.from_numpy(np.searchsorted(lo, io, side="right") - 1).to(dev)
        D = X[:, torch.from_numpy(io).to(dev)].to(dt) - cen[so].T  # about the centroid (no cancellation)
        no = torch.zeros(P, dtype=dt, device=dev).index_add_(0, so, torch.ones(so.numel(), dtype=dt, device=dev))
        Nin = Nf - no
        ok = Nin >= 3
        s1 = torch.zeros(P, 3, dtype=dt, device=dev).index_add(0, so, D.T)
        s2 = torch.zeros(P, 9, dtype=dt, device=dev).index_add(0, so, (D.T[:, :, None] * D.T[:, None, :]).reshape(-1, 9)).view(P, 3, 3)
        Ni = Nin.clamp_min(1.0)
        delta = -s1 / Ni[:, None]  # inlier centroid - centroid
        Cin = torch.where(ok[:, None, None], (Nf[:, None, None] * C - s2) / Ni[:, None, None] - delta[:, :, None] * delta[:, None, :], C)
        n, d, _ = _planes_from_cov(Cin, torch.where(ok[:, None], cen + delta, cen), S)
        # next round: the segments whose plane turned by more than 1 mrad (the others keep their inliers)
        act = np.flatnonzero(((n.detach() * nd).sum(1).abs() < math.cos(1e-3)).cpu().numpy())
        if act.size == 0:
            break
    return n, d


def _update_outliers(out, Xn: np.ndarray, noise, lo: np.ndarray, hi: np.ndarray, act: np.ndarray, n: np.ndarray, d: np.ndarray,
                     rms: np.ndarray, k: float) -> np.ndarray:
    """One round's outlier test (:func:`.rings.plane_outliers`) of the segments ``act`` (planes
    ``n (P,3)``, ``d (P,)``, ``rms (P,)``; segment ``j`` holds ``Xn[:, lo[j]:hi[j]]``), merged
    into the mask of the round before (``out``; ``None`` in the first round)."""
    from .rings import plane_outliers

    o_ = plane_outliers(Xn, noise, lo[act], hi[act], n[act], d[act], rms[act], k)
    if out is None:
        return o_
    for j in act.tolist():  # only the segments whose plane moved were tested again
        out[lo[j]:hi[j]] = o_[lo[j]:hi[j]]
    return out


def _outlier_sums_kernel(X, io, so, cen, P):
    """Counts ``(P,)``, sums ``(P,3)`` and summed outer products ``(P,3,3)`` (float64) of the points
    ``X[:, io]`` about their segment's centroid ``cen[so]`` (``so`` the segment of each), in the
    order of ``io``."""
    no = np.zeros(P)
    s1 = np.zeros((P, 3))
    s2 = np.zeros((P, 3, 3))
    q = np.zeros(3)
    for t in range(io.size):
        j = so[t]
        for a in range(3):
            q[a] = np.float64(X[a, io[t]]) - cen[j, a]
        no[j] += 1.0
        for a in range(3):
            s1[j, a] += q[a]
            for b in range(3):
                s2[j, a, b] += q[a] * q[b]
    return no, s1, s2


def _trimmed_planes_np(X: Tensor, lo: np.ndarray, hi: np.ndarray, C: Tensor, cen: Tensor, S: Tensor | None, n: Tensor,
                       d: Tensor, noise, k: float, iters: int) -> tuple[Tensor, Tensor]:
    """:func:`_trimmed_planes` without gradients on the CPU: the same rounds in float64 with the
    compiled outlier test, moment sums and plane fits (:func:`.fits_jit._cov_planes_kernel`);
    results in ``C``'s dtype."""
    from . import fits_jit

    P = int(cen.shape[0])
    Xn = X.detach().numpy()
    C64 = np.ascontiguousarray(C.numpy(), dtype=np.float64)
    cen64 = np.ascontiguousarray(cen.numpy(), dtype=np.float64)
    S64 = np.ascontiguousarray(S.numpy(), dtype=np.float64) if S is not None else np.zeros((P, 3, 3))
    n64 = np.ascontiguousarray(n.detach().numpy(), dtype=np.float64)
    d64 = np.ascontiguousarray(d.detach().numpy(), dtype=np.float64)
    Nf = (hi - lo).astype(np.float64)
    Cin, out, act = C64, None, np.arange(P)
    for _ in range(iters):
        nd = n64
        rms = np.sqrt(np.maximum(np.einsum("pi,pij,pj->p", nd, Cin, nd), 0.0))
        out = _update_outliers(out, Xn, noise, lo, hi, act, nd, d64, rms, k)
        io = np.flatnonzero(out)
        if io.size == 0:
            break
        so = np.searchsorted(lo, io, side="right") - 1
        no, s1, s2 = _outlier_sums_kernel(Xn, io, so, cen64, P)
        Nin = Nf - no
        ok = Nin >= 3
        Ni = np.maximum(Nin, 1.0)
        delta = -s1 / Ni[:, None]  # inlier centroid - centroid
        Cin = np.where(ok[:, None, None], (Nf[:, None, None] * C64 - s2) / Ni[:, None, None] - delta[:, :, None] * delta[:, None, :], C64)
        n64, d64, _ = fits_jit._cov_planes_kernel(np.ascontiguousarray(Cin), np.ascontiguousarray(np.where(ok[:, None], cen64 + delta, cen64)),
                                                  S64, S is not None)
        # next round: the segments whose plane turned by more than 1 mrad (the others keep their inliers)
        act = np.flatnonzero(np.abs((n64 * nd).sum(1)) < math.cos(1e-3))
        if act.size == 0:
            break
    dt = C.dtype
    return torch.from_numpy(n64).to(dt), torch.from_numpy(d64).to(dt)


#: at most this many concentration steps (refit on the kept share, re-select) of :func:`_strip_planes`
_STRIP_ITERS = 8
#: the concentration steps run on a regular subsample of at most ~this many points per strip
_STRIP_PTS = 2048


def _strip_planes(X: Tensor, lo: np.ndarray, hi: np.ndarray, S: Tensor | None, n: Tensor, d: Tensor, lam: Tensor,
                  cen: Tensor, noise, keep: float, strip_var: float, iters: int = _STRIP_ITERS) -> tuple[Tensor, Tensor]:
    """Least-trimmed plane fits of the *strips* among ``P`` plane segments (``X``, ``lo``, ``hi``,
    ``S``, ``n``, ``d`` as in :func:`_trimmed_planes`; ``lam (P,3)`` the eigenvalues of their
    scatters, ``cen (P,3)`` centroids).

    A strip (a table leg, a desk or shelf front at 2-3 m of Kinect: its narrow in-plane variance
    ``lam[:, 1]`` below ``strip_var`` squared noise bounds ``sigma(z)^2`` at its centroid) often
    holds a band of the face it creases with, seen at a grazing angle (a leg's side face: 20 % of
    its pixels, up to a leg's depth behind its plane). That band lies within the pixel tolerance of
    the plane it tilts, so the trimmed fit keeps it (22-25 deg on the legs of the synthetic table
    far view). Here the plane is refitted to the ``keep`` share of the strip's pixels nearest to it
    (residual in units of ``sigma cos``), re-selected from the new plane, until the sets stop
    changing (at most ``iters`` times; least trimmed squares' concentration steps, all strips of
    the frame at once, detached, on the CPU). The final fit of the kept pixels is differentiable;
    errors-in-variables with ``S``. Other segments keep their planes."""
    P = int(n.shape[0])
    if P == 0 or keep >= 1.0 or strip_var <= 0:
        return n, d
    zc = cen[:, 2].detach().clamp_min(1e-6)
    sg = noise(zc)
    sg = sg if isinstance(sg, Tensor) else torch.full_like(zc, float(sg))
    cand = np.flatnonzero(((lam[:, 1].detach() < strip_var * sg.to(lam.dtype) ** 2).cpu().numpy()) & (hi - lo >= 20))
    if cand.size == 0:
        return n, d
    m = int(cand.size)
    St = None if S is None else S.detach()[torch.from_numpy(cand).to(S.device)].cpu().to(torch.float64)
    nj = n.detach()[torch.from_numpy(cand).to(n.device)].cpu().numpy().astype(np.float64)
    dj = d.detach()[torch.from_numpy(cand).to(d.device)].cpu().numpy().astype(np.float64)

    def strip_points(step: np.ndarray):
        """every ``step[j]``-th point of strip ``j`` (contiguous per strip): indices into X, strip
        of each, starts, counts, the points (float64), noise bounds and inverse ranges"""
        idx = [np.arange(lo[j], hi[j], st_) for j, st_ in zip(cand.tolist(), step.tolist())]
        cnt = np.array([len(q) for q in idx], np.int64)
        pidx = np.concatenate(idx)
        Xd = X.detach()[:, torch.from_numpy(pidx).to(X.device)].cpu().numpy().astype(np.float64)
        sz = noise(torch.from_numpy(np.maximum(Xd[2], 1e-6)))
        sz = sz.numpy() if isinstance(sz, Tensor) else np.full(Xd.shape[1], float(sz))
        inv_r = 1.0 / np.sqrt(np.maximum((Xd * Xd).sum(0), 1e-24))
        return pidx, np.repeat(np.arange(m), cnt), np.concatenate([[0], np.cumsum(cnt)[:-1]]), cnt, Xd, sz, inv_r

    def select(nj, dj, seg, start, cnt, Xd, sz, inv_r):
        """the ``keep`` share of each strip's points nearest to its plane (residual / sigma cos)"""
        dot = (nj[seg] * Xd.T).sum(1)
        q = np.abs(dot + dj[seg]) / (sz * np.maximum(np.abs(dot) * inv_r, 0.2))
        k_ = np.minimum(cnt, np.maximum(3, np.ceil(keep * cnt).astype(np.int64)))
        thr = np.array([np.partition(q[a:a + c_], kk - 1)[kk - 1] for a, c_, kk in zip(start.tolist(), cnt.tolist(), k_.tolist())])
        return q <= thr[seg]

    # the concentration steps on a regular subsample of <= _STRIP_PTS points per strip
    full = (hi - lo)[cand].astype(np.int64)
    _, seg, start, cnt, Xd, sz, inv_r = strip_points(np.maximum(1, full // _STRIP_PTS))
    if iters <= 0:
        return n, d
    from . import fits_jit

    if fits_jit.available():  # strip by strip in one compiled loop (the same steps)
        nj, dj = np.ascontiguousarray(nj), np.ascontiguousarray(dj)
        fits_jit._strip_steps_kernel(Xd, np.ascontiguousarray(sz, np.float64), inv_r, start, cnt, nj, dj,
                                     np.zeros((m, 3, 3)) if St is None else np.ascontiguousarray(St.numpy()), St is not None,
                                     float(keep), int(iters))
    else:
        F = np.concatenate([np.ones((1, Xd.shape[1])), Xd, (Xd[:, None, :] * Xd[None, :, :]).reshape(9, -1)], 0).T  # (N,13) moments
        kept = None
        for _ in range(iters):
            new = select(nj, dj, seg, start, cnt, Xd, sz, inv_r)
            if kept is not None and np.array_equal(new, kept):
                break
            kept = new
            mo = np.add.reduceat(F * kept[:, None], start, axis=0)  # (m,13): strips are contiguous
            c = mo[:, 1:4] / mo[:, :1]
            C = mo[:, 4:].reshape(m, 3, 3) / mo[:, :1, None] - c[:, :, None] * c[:, None, :]
            nt_, dt_, _ = _planes_from_cov(torch.from_numpy(0.5 * (C + C.transpose(0, 2, 1))), torch.from_numpy(c), St)
            nj, dj = nt_.numpy(), dt_.numpy()
    # the final selection on all of the strips' pixels
    pidx, seg, start, cnt, Xd, sz, inv_r = strip_points(np.ones(m, np.int64))
    kept = select(nj, dj, seg, start, cnt, Xd, sz, inv_r)
    # the final fits of the kept pixels (differentiable w.r.t. the points)
    kp = torch.from_numpy(pidx[kept]).to(X.device)
    ks = torch.from_numpy(seg[kept]).to(X.device)
    Xk = X[:, kp]
    dt = X.dtype
    m0 = torch.zeros(m, dtype=dt, device=X.device).index_add_(0, ks, torch.ones(ks.numel(), dtype=dt, device=X.device))
    ck = torch.zeros(m, 3, dtype=dt, device=X.device).index_add(0, ks, Xk.T) / m0[:, None]
    Dk = Xk.T - ck[ks]
    Ck = torch.zeros(m, 9, dtype=dt, device=X.device).index_add(0, ks, (Dk[:, :, None] * Dk[:, None, :]).reshape(-1, 9)).view(m, 3, 3) / m0[:, None, None]
    ci = torch.from_numpy(cand).to(n.device)
    nf, df, _ = _planes_from_cov(Ck.to(n.dtype), ck.to(n.dtype), None if S is None else S[ci])
    n = n.index_copy(0, ci, nf)
    d = d.index_copy(0, ci, df)
    return n, d


def _mean_outer_into(C, k, X, a, b, m0, m1, m2, w, weighted):
    """``C[k] =`` the mean of ``q q^T`` over the points ``t = a .. b-1`` of ``X (3,N)``, ``q = X[:, t] - m``
    (times ``w[t]`` when ``weighted``); float64 sums."""
    c00 = c01 = c02 = c11 = c12 = c22 = 0.0
    for t in range(a, b):
        q0 = X[0, t] - m0
        q1 = X[1, t] - m1
        q2 = X[2, t] - m2
        if weighted:
            q0, q1, q2 = q0 * w[t], q1 * w[t], q2 * w[t]
        c00 += q0 * q0
        c01 += q0 * q1
        c02 += q0 * q2
        c11 += q1 * q1
        c12 += q1 * q2
        c22 += q2 * q2
    n = b - a
    C[k, 0, 0], C[k, 0, 1], C[k, 0, 2] = c00 / n, c01 / n, c02 / n
    C[k, 1, 0], C[k, 1, 1], C[k, 1, 2] = c01 / n, c11 / n, c12 / n
    C[k, 2, 0], C[k, 2, 1], C[k, 2, 2] = c02 / n, c12 / n, c22 / n


def _segment_moments_kernel(X, st, cov):
    """Centroids ``(S,3)`` and, where ``cov[k]``, scatters ``(S,3,3)`` (about the centroid, per
    point) of the segments ``X[:, st[k]:st[k+1]]`` of the label-sorted points ``X (3,N)``; float64
    sums in one compiled pass per segment (two for a scatter)."""
    S = st.size - 1
    cen = np.zeros((S, 3))
    C = np.zeros((S, 3, 3))
    for k in range(S):
        a = st[k]
        b = st[k + 1]
        if b <= a:
            continue
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        for t in range(a, b):
            s0 += X[0, t]
            s1 += X[1, t]
            s2 += X[2, t]
        n = b - a
        m0, m1, m2 = s0 / n, s1 / n, s2 / n
        cen[k, 0], cen[k, 1], cen[k, 2] = m0, m1, m2
        if not cov[k]:
            continue
        _mean_outer_into(C, k, X, a, b, m0, m1, m2, X[0], False)
    return cen, C


def _noise_scatter_kernel(X, w, offs):
    """``(P,3,3)``: the mean of ``(w p)(w p)^T`` over each group ``offs[j]:offs[j+1]`` of the points
    ``X (3,M)`` with weights ``w (M,)`` (the planes' noise scatters, :func:`_planes_from_cov`)."""
    P = offs.size - 1
    S = np.zeros((P, 3, 3))
    for j in range(P):
        a = offs[j]
        b = offs[j + 1]
        if b <= a:
            continue
        _mean_outer_into(S, j, X, a, b, 0.0, 0.0, 0.0, w, True)
    return S


def _plane_noise_scatters_kernel(X, st, planes, zk, nk, sa, s0):
    """The planes' noise scatters of :func:`describe_frame` from the label-sorted points ``X (3,N)``
    (segment ``k`` = ``X[:, st[k]:st[k+1]]``): every ``max(1, n // 4096)``-th point of each segment
    of ``planes`` gathered as float64, their weights ``sigma(z) / z`` (``z = max(p_z, 1e-6)``; the
    noise model's bins ``zk``/``nk``, ``sa``, ``s0``: :func:`.rings._noise_kernel` in one call, in its
    form for more than 4096 values when the subsamples hold more), then
    :func:`_noise_scatter_kernel` (the NumPy gathers of the subsamples, compiled)."""
    P = planes.size
    offs = np.zeros(P + 1, np.int64)
    for j in range(P):
        a, b = st[planes[j]], st[planes[j] + 1]
        offs[j + 1] = offs[j] + (b - a + max(1, (b - a) // 4096) - 1) // max(1, (b - a) // 4096)
    M = offs[P]
    Xs = np.empty((3, M))
    zs = np.empty(M)
    i = 0
    for j in range(P):
        a, b = st[planes[j]], st[planes[j] + 1]
        for t in range(a, b, max(1, (b - a) // 4096)):
            x0, x1, x2 = np.float64(X[0, t]), np.float64(X[1, t]), np.float64(X[2, t])
            Xs[0, i], Xs[1, i], Xs[2, i] = x0, x1, x2
            zs[i] = x2 if x2 > 1e-6 else 1e-6
            i += 1
    w = _noise_kernel(zs, zk, nk, sa, s0, M > 4096)  # one call: its simple loop, branch-free
    for i in range(M):
        w[i] = w[i] / zs[i]
    return _noise_scatter_kernel(Xs, w, offs)


def segment_moments(X: np.ndarray, st: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroids ``(S,3)`` and, where ``cov (S,)`` is set, scatters ``(S,3,3)`` of the label-sorted
    points ``X (3,N)`` (segment ``k`` = ``X[:, st[k]:st[k+1]]``; float64; compiled, numba only)."""
    return _segment_moments_kernel(np.ascontiguousarray(X), np.ascontiguousarray(st, np.int64), np.ascontiguousarray(cov, np.bool_))


def _label_keys(L: Tensor, S: int) -> np.ndarray:
    """``labels + 1`` as the narrowest unsigned/signed NumPy integer array (fast radix sort)."""
    dt = torch.uint8 if S < 255 else (torch.int16 if S < 32000 else torch.int32)
    return (L.reshape(-1) + 1).to(dt).cpu().numpy()


def describe_frame(fs, points: Tensor, K: Tensor, color: Tensor | None = None, hulls: bool = True,
                   eps_px: float = 1.5, min_hole_px: float = 25.0, edge_px: float = 0.25, k_fit: float = 0.0) -> list[Segment]:
    """Records for one frame from a :class:`~.grg.FrameSeg`.

    Args:
        fs: GRG result (labels ``(H,W)`` + models; optional ``counts`` = pixel counts of label -1
            and every label, ``rms``).
        points: ``(3,H,W)`` points, metres (may require grad: plane ``n, d``, centroids, cylinder
            heights and the plane hulls keep the graph).
        K: ``(3,3)``; color: optional ``(3,H,W)`` in ``[0,1]``.
        hulls: trace contours (``cv2.findContours`` + Douglas-Peucker ``eps_px`` pixels), holes of
            at least ``min_hole_px`` pixels, moved ``edge_px`` pixels from the boundary pixel
            centres towards the pixel edges (:func:`.contours.mask_polygons`), lifted to 3-D on the
            primitive: the vertices' rays intersected with the plane (:func:`.contours.lift_plane`)
            or the cylinder (:func:`.contours.lift_cylinder`); an "other" segment's vertices are
            points of its own pixels (:func:`.contours.lift_points`).
        k_fit: robust plane fits (:func:`_trimmed_planes`): pixels farther than ``k_fit`` noise units
            (``max(sigma cos, rms)``) from their segment's plane do not enter its reported plane
            (0 = plain fit of all pixels; needs ``fs.noise``, the depth-noise model).
    Returns:
        :class:`~env3d_torch.types.Segment` records, in label order (empty labels skipped).
    """
    L = fs.labels
    H, W = L.shape
    S = int(fs.type.shape[0])
    if S == 0:
        return []
    dt, dev = points.dtype, points.device
    key = _label_keys(L, S)
    cnts = getattr(fs, "counts", None)  # pixel counts per label from the GRG stage (index -1 first)
    cnts = np.bincount(key, minlength=S + 1) if cnts is None else np.asarray(cnts)
    key2 = key.reshape(H, W)
    Pf = points.reshape(3, -1)
    from . import rings as _rk

    boxes = None
    if dev.type == "cpu" and _rk.available():  # pixels grouped by label + bounding boxes, one compiled pass
        order, st_, boxes = _rk.label_index_numba(key, S, W)
        few = False
        st = st_.tolist()
        sel = torch.from_numpy(order)
        pts_all = Pf.index_select(1, sel)  # (3,Nl), label-sorted
        boxes = boxes.tolist()
    else:
        few = S <= _FEW
    if not few and boxes is None:  # counting sort of the pixels by label; only the labelled ones are gathered
        order = np.argsort(key, kind="stable")
        st = np.concatenate([[0], np.cumsum(cnts[1:])]).tolist()  # offsets into the labelled buffer
        sel = torch.from_numpy(order[int(cnts[0]):].astype(np.int64)).to(dev)
        pts_all = Pf.index_select(1, sel)  # (3,Nl), label-sorted
    # depth noise moves a point along its ray: p -> p + e p / z with e ~ N(0, sigma(z)^2). The
    # expected noise scatter of a plane segment, mean sigma^2 (p/z)(p/z)^T, makes its plane fit an
    # errors-in-variables one (_planes_from_cov). Without it, the normal of a narrow strip whose
    # width is comparable to the noise (a table leg, a desk edge at 2 m of Kinect) tilts towards the
    # strip's narrow direction; on well-conditioned segments it changes little. The noise scatter
    # is a property of the sensor model (no gradient).
    noise = getattr(fs, "noise", None)
    sel_parts = []
    types = fs.type.tolist()
    mom = None
    if boxes is not None and not points.requires_grad:  # every centroid and plane scatter in one compiled pass
        cen_np, C_np = segment_moments(pts_all.numpy(), st_, np.asarray(types) == 0)
        mom = (torch.from_numpy(cen_np).to(dt), torch.from_numpy(C_np).to(dt))
    rms = fs.rms.tolist() if hasattr(fs, "rms") else [None] * S
    recs, plane_C, plane_S, plane_cen, plane_k, plane_pts = [], [], [], [], [], []
    polys = {}  # k -> (list of (N,2) uv arrays)
    traced = None  # every label's contours in one trace (contours.label_polygons: the same polygons)
    if hulls and boxes is not None and edge_px == 0.25:
        traced = label_polygons(key2, boxes, [k for k in range(S) if int(cnts[k + 1]) > 0], eps_px, min_hole_px)
    for k in range(S):
        n_k = int(cnts[k + 1])
        if n_k == 0:
            continue
        m = key2 == (k + 1) if (few or (hulls and boxes is None)) else None
        if few:  # a few segments: their masks (needed for the contours anyway) instead of a sort
            idx_k = torch.from_numpy(np.flatnonzero(m)).to(dev)
            sel_parts.append(idx_k)
            pts3 = Pf.index_select(1, idx_k)
        else:
            pts3 = pts_all[:, st[k]: st[k + 1]]  # a view
        cen = pts3.mean(1) if mom is None else mom[0][k]
        typ = types[k]
        params: dict = {}
        if typ == 0:
            plane_C.append(_cov3(pts3, cen) if mom is None else mom[1][k])
            if noise is not None and mom is None:  # an average: a regular subsample is enough (noise scatters below, batched)
                plane_S.append(pts3.detach()[:, :: max(1, pts3.shape[1] // 4096)])
            plane_cen.append(cen)
            plane_k.append(k)
            plane_pts.append(pts3)
        elif typ == 1:
            ax = fs.n[k].to(dt)
            o = fs.o[k].to(dt)
            hts = ax @ (pts3 - o[:, None])
            params = {"axis": ax, "origin": o, "radius": fs.r[k].to(dt), "height": torch.stack([hts.min(), hts.max()])}
        if hulls:
            if traced is not None:
                c0, r0, w, h = boxes[k]
                poly, hls = traced[k]
            else:
                if boxes is not None:  # the mask in its bounding box only
                    c0, r0, w, h = boxes[k]
                    mb = key2[r0:r0 + h, c0:c0 + w] == (k + 1)
                else:
                    c0, r0, w, h = cv2_bbox(m)
                    mb = m[r0:r0 + h, c0:c0 + w]
                poly, hls = mask_polygons(mb, eps_px, min_area_px=min_hole_px, edge_px=edge_px)
            if poly is not None:
                off = np.array([c0, r0])
                polys[k] = [q + off for q in [poly] + hls]
        recs.append((k, n_k, cen, typ, params))
    if few:
        sel = torch.cat(sel_parts) if sel_parts else torch.zeros(0, dtype=torch.long, device=dev)
    if plane_S:  # noise scatters mean sigma(z)^2 (p/z)(p/z)^T, one noise-model call for all planes
        zs = torch.cat([p3[2] for p3 in plane_S]).clamp_min(1e-6)
        w_all = torch.split(noise(zs).to(dt) / zs, [p3.shape[1] for p3 in plane_S])  # sigma(z) / z
        qs = [p3 * w3[None] for p3, w3 in zip(plane_S, w_all)]  # sigma(z) p / z: the noise step along each ray
        plane_S = [q3 @ q3.T / q3.shape[1] for q3 in qs]
    elif mom is not None and noise is not None and plane_k and hasattr(noise, "kernel_args") and noise.kernel_args() is not None:
        # the same subsamples, weights and scatters in one compiled pass over the sorted points
        plane_S = list(torch.from_numpy(_plane_noise_scatters_kernel(pts_all.numpy(), np.asarray(st_, np.int64),
                                                                     np.asarray(plane_k, np.int64), *noise.kernel_args())).to(dt))
    elif mom is not None and noise is not None and plane_k:  # the same subsamples and scatters, compiled (float64)
        subs = [np.arange(st[k], st[k + 1], max(1, (st[k + 1] - st[k]) // 4096)) for k in plane_k]
        sub, cnt_s = np.concatenate(subs), np.array([q.size for q in subs])
        Xs = pts_all.numpy()[:, sub].astype(np.float64)
        zs = np.maximum(Xs[2], 1e-6)
        args = noise.kernel_args() if hasattr(noise, "kernel_args") else None
        if args is not None:
            sg = _rk._noise_kernel(zs, *args, zs.size > 4096)
        else:
            sg = np.asarray(noise(torch.from_numpy(zs)), np.float64).reshape(-1)
        offs = np.concatenate([[0], np.cumsum(cnt_s)]).astype(np.int64)
        plane_S = list(torch.from_numpy(_noise_scatter_kernel(Xs, sg / zs, offs)).to(dt))
    # planes: one batched eigen-decomposition
    plane_of = {}
    if plane_k:
        C_all, cen_all = torch.stack(plane_C), torch.stack(plane_cen)
        S_all = torch.stack(plane_S) if plane_S else None
        n_p, d_p, lam_p = _planes_from_cov(C_all, cen_all, S_all)
        if k_fit > 0 and noise is not None:  # robust refit without the pixels far off the plane
            if few:
                X = torch.cat(plane_pts, 1)
                hi_ = np.cumsum([int(q.shape[1]) for q in plane_pts])
                lo_ = hi_ - np.array([int(q.shape[1]) for q in plane_pts])
            else:  # the label-sorted buffer: the plane segments' slices
                X, lo_, hi_ = pts_all, np.array([st[k] for k in plane_k]), np.array([st[k + 1] for k in plane_k])
            n_p, d_p = _trimmed_planes(X, lo_, hi_, C_all, cen_all, S_all, n_p, d_p, noise, k_fit)
            prm = getattr(fs, "prm", None)  # the segmentation's thresholds (GRGParams), when given
            if prm is not None and float(getattr(prm, "strip_keep", 1.0)) < 1.0:
                n_p, d_p = _strip_planes(X, lo_, hi_, S_all, n_p, d_p, lam_p, cen_all, noise, float(prm.strip_keep), float(prm.strip_var))
        plane_of = {k: j for j, k in enumerate(plane_k)}
    # contours: planes by one ray-plane intersection, the rest from the point image
    hull_of: dict = {}
    if polys:
        pk = [k for k in polys if k in plane_of]
        if pk:  # planes: the rays intersected with the plane
            uv, rep = _vertices(pk, polys, [plane_of[k] for k in pk])
            rep = torch.as_tensor(rep, device=dev)
            _split_into(hull_of, pk, polys, lift_plane(uv, K, n_p[rep], d_p[rep]))
        ck = [k for k in polys if k not in plane_of and types[k] == 1]
        if ck:  # cylinders: the rays intersected with the cylinder
            uv, rep = _vertices(ck, polys, ck)
            rep = torch.as_tensor(rep, device=dev)
            _split_into(hull_of, ck, polys, lift_cylinder(uv, K, fs.n[rep].to(dt), fs.o[rep].to(dt), fs.r[rep].to(dt)))
        ok = [k for k in polys if k not in plane_of and types[k] != 1]
        if ok:  # no primitive: from the point image, each vertex on a pixel of its own segment
            uv, ids = _vertices(ok, polys, [k + 1 for k in ok])  # (the keys of key2)
            _split_into(hull_of, ok, polys, lift_points(uv, points, key2, ids))
    cols = None
    if color is not None:
        if color.device.type == "cpu":  # one image-wide OpenCV conversion + NumPy histograms, no gathers
            cols = _dominant_colors_image(color, key, S, cnts)
        else:
            seg = torch.from_numpy(np.repeat(np.arange(S), cnts[1:])).to(dev)
            cols = dominant_colors(color.reshape(3, -1).index_select(1, sel), seg, S,
                                   counts=torch.from_numpy(np.asarray(cnts[1:], np.int64)).to(dev))
    out = []
    for k, n_pix, cen, typ, params in recs:
        extra = {"rms": rms[k]}
        if typ == 0:
            j = plane_of[k]
            params = {"normal": n_p[j], "d": d_p[j]}
            extra["plane_eig"] = lam_p[j].detach()
        hull, holes = hull_of.get(k, (None, []))
        out.append(Segment(id=k, cls=_CLS.get(typ, SurfaceClass.OTHER), n_pixels=int(n_pix), centroid=cen, params=params,
                           hull=hull, holes=holes, color=None if cols is None else cols[k], extra=extra))
    return out


def cv2_bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    """Bounding box ``(x, y, w, h)`` of the non-zero pixels of a bool/uint8 mask (OpenCV)."""
    import cv2

    return cv2.boundingRect(mask.view(np.uint8))


def _vertices(ks: list, polys: dict, owner: list) -> tuple[np.ndarray, np.ndarray]:
    """All polygon vertices of the segments ``ks`` (outer contour, then holes, segment by segment)
    as ``(V,2)`` pixel coordinates, and ``owner[i]`` repeated for each vertex of ``ks[i]``."""
    uv = np.concatenate([q for k in ks for q in polys[k]])
    return uv, np.repeat(owner, [sum(len(q) for q in polys[k]) for k in ks])


def _split_into(dst: dict, ks: list, polys: dict, xyz: Tensor) -> None:
    sizes = [len(q) for k in ks for q in polys[k]]
    parts = list(torch.split(xyz, sizes))
    i = 0
    for k in ks:
        m = len(polys[k])
        dst[k] = (parts[i], parts[i + 1: i + m])
        i += m


from .rings import jit_all as _jit_all, _noise_kernel  # noqa: E402  (the kernels call the compiled noise kernel)

_jit_all(globals(), ("_mean_outer_into", "_segment_moments_kernel", "_noise_scatter_kernel", "_plane_noise_scatters_kernel",
                     "_outlier_sums_kernel"))
