"""Segment adjacency graph from a label image and the refinement merge (6.54-6.55).

Border pixel pairs are the 4-neighbour pairs with different labels (both labelled and
depth-continuous), found with tensor ops on the flat label image. Graph edges are the unique
label pairs with their pair counts. Refinement: a border pair is *smooth* when both pixels fit
the model of the union of the two segments (the union plane, recomputed from the two segments'
own points only, as the source recomputes border normals from same-segment neighbours); two
segments merge when their union is one plane within the noise and the share of smooth border
pairs exceeds ``s_th`` (6.55). Merging repeats to a fixed point (connected components of the
accepted edges, SciPy).
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

__all__ = ["border_pairs", "segment_graph", "merge_cell_regions", "merge_segments"]


def border_pairs(L: Tensor, H: int, W: int, z: Tensor | None = None, jump: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Border pixel pairs of a flat label image ``L (H*W,)``.

    Returns ``(pa, pb)`` flat pixel indices with ``L[pa] != L[pb]``, both ``>= 0`` (and
    ``|z[pa]-z[pb]| <= jump[pa]`` when ``z``/``jump`` are given).
    """
    idx = torch.arange(H * W, device=L.device).view(H, W)
    a = torch.cat([idx[:, :-1].reshape(-1), idx[:-1, :].reshape(-1)])
    b = torch.cat([idx[:, 1:].reshape(-1), idx[1:, :].reshape(-1)])
    la, lb = L[a], L[b]
    m = (la != lb) & (la >= 0) & (lb >= 0)
    if z is not None and jump is not None:
        m &= (z[a] - z[b]).abs() <= jump[a]
    return a[m], b[m]


def segment_graph(L: Tensor, H: int, W: int, z: Tensor | None = None, jump: Tensor | None = None) -> dict:
    """Graph of touching segments: ``edges (E,2)`` (lo, hi labels), ``count (E,)`` border pairs,
    and the pair list with ``edge_of_pair`` (index into edges)."""
    pa, pb = border_pairs(L, H, W, z, jump)
    la, lb = L[pa], L[pb]
    lo, hi = torch.minimum(la, lb), torch.maximum(la, lb)
    R = int(L.max().item()) + 1 if L.numel() else 0
    key = lo * max(R, 1) + hi
    uk, inv, cnt = torch.unique(key, return_inverse=True, return_counts=True)
    edges = torch.stack([uk // max(R, 1), uk % max(R, 1)], 1)
    return {"edges": edges, "count": cnt, "pa": pa, "pb": pb, "edge_of_pair": inv}


def _cell_border_pairs(Lc: Tensor) -> tuple[Tensor, Tensor]:
    """Flat indices of 4-neighbour cell pairs with different labels, both ``>= 0`` (the row
    pairs in raster order, then the column pairs; one compiled pass on the CPU with numba)."""
    Hc, Wc = Lc.shape
    if Lc.device.type == "cpu" and Lc.dtype == torch.int64:
        from . import rings as _rk

        if _rk.available():
            a, b = _rk._cell_border_pairs_kernel(Lc.contiguous().numpy())
            return torch.from_numpy(a), torch.from_numpy(b)
    idx = torch.arange(Hc * Wc, device=Lc.device).view(Hc, Wc)
    a = torch.cat([idx[:, :-1].reshape(-1), idx[:-1, :].reshape(-1)])
    b = torch.cat([idx[:, 1:].reshape(-1), idx[1:, :].reshape(-1)])
    Lf = Lc.reshape(-1)
    la, lb = Lf[a], Lf[b]
    m = (la != lb) & (la >= 0) & (lb >= 0)
    return a[m], b[m]


def _mutual_best(E0: Tensor, E1: Tensor, acc: Tensor, score: Tensor, R: int) -> Tensor:
    """Accepted edges that are the best-scoring (lowest ``score``) accepted edge of *both* of their
    nodes: disjoint pairs, each tested on its own (used where a chain of accepted edges is not one
    plane as a whole)."""
    sc = torch.where(acc, score, torch.full_like(score, float("inf")))
    best = torch.full((R,), float("inf"), dtype=sc.dtype, device=sc.device)
    best = best.scatter_reduce(0, E0, sc, "amin").scatter_reduce(0, E1, sc, "amin")
    return acc & (sc <= best[E0]) & (sc <= best[E1]) & torch.isfinite(sc)


def _noise_kernel_args(noise):
    """The compiled merges' noise-model arguments (:meth:`.cells.NoiseModel.kernel_args`), or
    ``None`` for another noise callable (the tensor rounds then run)."""
    from .cells import NoiseModel

    return noise.kernel_args() if isinstance(noise, NoiseModel) else None


def merge_cell_regions(Lc: Tensor, ms, cmu: Tensor, sig_c: Tensor, noise, prm, max_rounds: int = 8) -> Tensor:
    """Refinement (6.54-6.55) on the cell grid: touching regions whose union is one plane within
    the noise and whose border cell pairs are smooth (both cells fit the union plane; share
    ``> s_th``) are merged; repeated to a fixed point. Returns relabelled ``Lc`` (consecutive ids).
    """
    from . import fits_jit
    from .grg import _region_fit, plane_from_moments
    from .rings import edge_components

    n, s1, s2 = ms
    pa, pb = _cell_border_pairs(Lc)  # once; later rounds keep the pairs still between two regions
    nargs = _noise_kernel_args(noise)
    if (Lc.device.type == "cpu" and fits_jit.available() and nargs is not None and cmu.dtype == torch.float64
            and sig_c.dtype == torch.float64):
        # the same rounds compiled (fits_jit._cell_merge_kernel): a few dozen small tensor
        # operations per round are most of this stage's time in torch
        f = lambda t, *sh: np.ascontiguousarray(t.detach().reshape(*sh).numpy(), np.float64)  # noqa: E731
        out = fits_jit._cell_merge_kernel(
            Lc.contiguous().reshape(-1).numpy(), f(n, -1), f(s1, -1, 3), f(s2, -1, 9), f(cmu, -1, 3), f(sig_c, -1),
            pa.numpy().copy(), pb.numpy().copy(), *nargs,
            float(prm.alpha_th), float(prm.k_rms), float(prm.k_merge), float(prm.k_px), float(prm.s_th), int(max_rounds))
        return torch.from_numpy(out).view(Lc.shape)
    for _ in range(max_rounds):
        R = int(Lc.max()) + 1 if Lc.numel() else 0
        if R < 2:
            break
        Lf = Lc.reshape(-1)
        la, lb = Lf[pa], Lf[pb]
        m = la != lb
        pa, pb, la, lb = pa[m], pb[m], la[m], lb[m]
        if pa.numel() == 0:
            break
        lo, hi = torch.minimum(la, lb), torch.maximum(la, lb)
        key = lo * R + hi
        uk, inv, cnt = torch.unique(key, return_inverse=True, return_counts=True)
        E0, E1 = uk // R, uk % R
        m0, m1, m2, rn, _, rmu, rlam = _region_fit(Lc, n, s1, s2, R)
        rrms = rlam[:, 0].sqrt()
        # normal agreement of the two parts (mean-normal criterion, 6.53), within alpha_th and
        # within 3 predicted normal errors (sigma / sqrt(n * lambda_mid)) + 2 degrees
        from .cells import cos_incidence as _ci

        rsig = noise(rmu[:, 2]) * _ci(rn, rmu)
        dn = rsig / (m0 * rlam[:, 1]).clamp_min(1e-18).sqrt()
        th = (3.0 * (dn[E0] ** 2 + dn[E1] ** 2).sqrt() + math.radians(2.0)).clamp(max=prm.alpha_th)
        normal_ok = (rn[E0] * rn[E1]).sum(-1) >= torch.cos(th)
        nrm, d, mu, lam = plane_from_moments(m0[E0] + m0[E1], m1[E0] + m1[E1], m2[E0] + m2[E1])
        rms = lam[:, 0].sqrt()
        from .cells import cos_incidence

        sig = noise(mu[:, 2]) * cos_incidence(nrm, mu)
        # union within the noise, or not much worse than its parts when these are planar themselves
        worse = torch.minimum(torch.maximum(rrms[E0], rrms[E1]), prm.k_rms * sig)
        plane_ok = rms <= torch.maximum(prm.k_rms * sig, prm.k_merge * worse)
        # a union that is one plane within the predicted noise passes with the source's mean-normal
        # criterion alone (alpha_th, 6.53): the parts' normals then differ by no more than the
        # sensor's systematic, spatially correlated errors bend a plane (Kinect), which the
        # independent-noise prediction above does not cover
        normal_ok = normal_ok | ((rms <= prm.k_rms * sig) & ((rn[E0] * rn[E1]).sum(-1).abs() >= math.cos(prm.alpha_th)))
        muf = cmu.reshape(-1, 3)
        sgf = sig_c.reshape(-1)
        ra = ((muf[pa] * nrm[inv]).sum(-1) + d[inv]).abs() <= prm.k_px * torch.maximum(sgf[pa], rms[inv])
        rb = ((muf[pb] * nrm[inv]).sum(-1) + d[inv]).abs() <= prm.k_px * torch.maximum(sgf[pb], rms[inv])
        smooth = torch.zeros(uk.shape[0], dtype=torch.float64, device=Lc.device).index_add_(0, inv, (ra & rb).double())
        acc = plane_ok & normal_ok & (smooth / cnt.double() > prm.s_th)
        if not bool(acc.any()):
            break
        score = rms / (prm.k_rms * sig).clamp_min(1e-12)
        for attempt in range(2):
            nc, comp_t = edge_components(E0[acc], E1[acc], R)
            # chains of accepted pairs must still be one plane: components that are not keep their parts
            c0 = torch.zeros(nc, dtype=torch.float64, device=Lc.device).index_add_(0, comp_t, m0)
            c1 = torch.zeros(nc, 3, dtype=torch.float64, device=Lc.device).index_add_(0, comp_t, m1)
            c2 = torch.zeros(nc, 3, 3, dtype=torch.float64, device=Lc.device).index_add_(0, comp_t, m2)
            cn_, _, cmu_, clam = plane_from_moments(c0, c1, c2)
            csig = noise(cmu_[:, 2]) * _ci(cn_, cmu_)
            cworst = torch.zeros(nc, dtype=torch.float64, device=Lc.device).scatter_reduce_(0, comp_t, rrms, "amax", include_self=True)
            cok = clam[:, 0].sqrt() <= torch.maximum(prm.k_rms * csig, prm.k_merge * torch.minimum(cworst, prm.k_rms * csig))
            csize = torch.bincount(comp_t, minlength=nc)
            if bool(cok.all()) or attempt == 1:
                break
            # in the components that are not one plane as a whole, only the mutually best pairs
            in_bad = ((~cok) & (csize > 1))[comp_t[E0]]
            acc = (acc & ~in_bad) | _mutual_best(E0, E1, acc & in_bad, score, R)
        if not bool(cok.all()):
            if not bool(cok.any()):
                break
            # keep the good components' merges; regions of bad components keep their own id
            ok_r = cok[comp_t]
            newid = torch.where(ok_r, comp_t, nc + torch.arange(R, device=Lc.device))
            _, comp_t = torch.unique(newid, return_inverse=True)
        Lc = torch.where(Lc >= 0, comp_t[Lc.clamp_min(0)], Lc)
    return Lc


def _gap_pairs(L: Tensor, gap: int) -> tuple[Tensor, Tensor]:
    """Flat index pairs ``(pa, pb)`` of pixels ``k = 1..gap`` apart along a row or a column with
    different labels, both ``>= 0``, and only unlabelled pixels (``< 0``) between them."""
    H, W = L.shape
    if gap <= 1:
        lv = L >= 0
        dh = (L[:, 1:] != L[:, :-1]) & lv[:, 1:] & lv[:, :-1]
        dv = (L[1:, :] != L[:-1, :]) & lv[1:, :] & lv[:-1, :]
        from .cells import flat_nonzero

        ih = flat_nonzero(dh)
        iv = flat_nonzero(dv)
        a = torch.cat([(ih // (W - 1)) * W + ih % (W - 1), iv])
        return a, torch.cat([a[: ih.numel()] + 1, iv + W])
    free = L < 0
    pas, pbs = [], []
    idx = torch.arange(H * W, device=L.device).view(H, W)
    for k in range(1, max(1, gap) + 1):
        if k < W:
            a, b = L[:, :-k], L[:, k:]
            m = (a != b) & (a >= 0) & (b >= 0)
            for j in range(1, k):
                m &= free[:, j:W - k + j]
            pas.append(idx[:, :-k][m])
            pbs.append(idx[:, k:][m])
        if k < H:
            a, b = L[:-k, :], L[k:, :]
            m = (a != b) & (a >= 0) & (b >= 0)
            for j in range(1, k):
                m &= free[j:H - k + j, :]
            pas.append(idx[:-k, :][m])
            pbs.append(idx[k:, :][m])
    return torch.cat(pas), torch.cat(pbs)


def _smooth_pairs(pa: Tensor, pb: Tensor, inv: Tensor, Pf: Tensor, Lf: Tensor, sig: Tensor, nt: Tensor, dt_: Tensor, rms: Tensor,
                  k_px: float, inner: int, E: int, N: int) -> Tensor:
    """Smooth border pixel pairs per edge ``(E,)`` float64 of :func:`merge_segments`: both pixels of a
    pair ``(pa, pb)`` of edge ``inv`` fit the union plane ``nt, dt_`` within ``k_px max(sig, rms)``,
    each also through one of its ``inner`` same-segment pixels further inside along the pair."""
    tol = k_px * torch.maximum(sig.reshape(-1)[pa], rms.to(Pf.dtype)[inv])
    ra = ((Pf[:, pa].T * nt[inv]).sum(-1) + dt_[inv]).abs() <= tol
    rb = ((Pf[:, pb].T * nt[inv]).sum(-1) + dt_[inv]).abs() <= tol
    if inner:  # also judged up to ``inner`` pixels further inside each segment (see merge_segments)
        st = pb - pa
        for k_in in range(1, inner + 1):
            qa, qb = (pa - k_in * st).clamp(0, N - 1), (pb + k_in * st).clamp(0, N - 1)
            ok_a = Lf[qa] == Lf[pa]
            ok_b = Lf[qb] == Lf[pb]
            ra = ra | (ok_a & (((Pf[:, qa].T * nt[inv]).sum(-1) + dt_[inv]).abs() <= tol))
            rb = rb | (ok_b & (((Pf[:, qb].T * nt[inv]).sum(-1) + dt_[inv]).abs() <= tol))
    return torch.zeros(E, dtype=torch.float64, device=Pf.device).index_add_(0, inv, (ra & rb).double())


def merge_segments(L: Tensor, models, P: Tensor, sig: Tensor, jump: Tensor, noise, prm, first_new: int = 0,
                   max_rounds: int = 4, gap: int = 1, inner: int = 3) -> Tensor:
    """Refinement (6.54-6.55) on the final pixel labels: touching *plane* segments from different
    stages (cell growing, the curved stage's small planes, the half-block re-split) merge when their
    planes agree within their uncertainty and the union is one plane within the noise (the tests of
    :func:`merge_cell_regions`, on the segments' moment sums), and the share of smooth border pixel
    pairs (both pixels fit the union plane) exceeds ``s_th``. Merged segments keep the lowest id; the
    model table is updated in place (moments summed, plane refitted), other ids are left unused.

    The union passes as one plane also when it is not much worse than its worse part and the parts
    are offset from each other by no more than the pixel tolerance: the extra residual of the union,
    ``(RSS_u - RSS_a - RSS_b) / (n_a n_b / (n_a + n_b))`` (the mean squared offset of the two parts
    across the union plane), is ``<= (k_px sigma)^2``. This admits one face that bends slightly over
    its extent (scanner distortions larger than the local noise) and rejects steps and creases.

    With ``prm.k_step > 0`` a pair whose parts are a step apart where they meet does not merge even
    when its union is one plane within the noise (:func:`border_step`, the step beyond ``k_step
    max(sigma cos, rms_a, rms_b)``): a door 2 cm before its carcass, a table top's front face above
    the legs' front faces at 2-3 m of Kinect (3-4 pixel noise widths, so the union's RMS stays within
    ``k_rms`` noise). A chain of accepted pairs may still join them (the chain test as before).

    Only pairs with at least one segment ``>= first_new`` are tested (the cell-stage segments
    below it were already tested against each other by :func:`merge_cell_regions`). ``gap``: segments
    also touch across up to ``gap - 1`` unlabelled / invalid pixels (1 = 4-neighbours only).
    ``inner``: a border pixel also counts as fitting when one of its ``inner`` same-segment pixels
    further inside along the pair's direction fits (the border pixels themselves carry the scanner
    artefacts that cut a face into fragments; the source judges borders by same-segment neighbours).

    Args: ``L (H,W)`` labels, ``models`` the segment table, ``P (3,H,W)`` points, ``sig (H,W)`` noise
    bound, ``jump (H,W)`` depth-jump threshold (m). Returns the id map ``lut (R,)`` (old id -> merged
    id; apply it as ``lut[L]`` on the labelled pixels).
    """
    from .grg import plane_from_moments, PLANE
    from .cells import cos_incidence, lut_take, unique_keys
    from . import rings as _rk
    from . import fits_jit

    H, W = L.shape
    R = len(models)
    dev = L.device
    if R < 2:
        return torch.arange(R, device=dev)
    Pf = P.reshape(3, -1)
    is_pl = models.type == PLANE
    # border pixel pairs between two plane segments, depth-continuous (computed once; later rounds
    # relabel the pairs through the id map ``lut``)
    Lf = L.reshape(-1)
    zf = Pf[2]
    compiled = dev.type == "cpu" and _rk.available() and sig.dtype == Pf.dtype
    if compiled and gap <= 1:  # the same pairs, one compiled pass
        pa0, pb0 = (torch.from_numpy(x) for x in _rk._plane_pairs_kernel(
            Lf.contiguous().numpy(), zf.contiguous().numpy(), jump.reshape(-1).contiguous().numpy(), is_pl.contiguous().numpy(),
            int(first_new), H, W))
        la0, lb0 = Lf[pa0], Lf[pb0]
    else:
        pa0, pb0 = _gap_pairs(L, gap)
        la0, lb0 = Lf[pa0], Lf[pb0]
        m = (torch.maximum(la0, lb0) >= first_new) & is_pl[la0] & is_pl[lb0] & ((zf[pa0] - zf[pb0]).abs() <= jump.reshape(-1)[pa0])
        pa0, pb0, la0, lb0 = pa0[m], pb0[m], la0[m], lb0[m]
    lut = torch.arange(R, device=dev)
    if pa0.numel() == 0:
        return lut
    # the pairs' edges between the original segments (later rounds work on these few edges and map
    # every pair through its original edge: the pairs themselves are gathered once per round)
    uo, inv_o, cnt_o = unique_keys(torch.minimum(la0, lb0) * R + torch.maximum(la0, lb0), R * R, return_inverse=True, return_counts=True)
    O0, O1 = uo // R, uo % R
    tbl = (models.m0, models.m1, models.m2, models.n, models.d, models.o, models.s)
    nargs = _noise_kernel_args(noise)
    if compiled and fits_jit.available() and nargs is not None and all(t.dtype == torch.float64 and t.is_contiguous() for t in tbl):
        # the same rounds compiled (fits_jit._final_merge_kernel); the table is updated in place as
        # below (the moment counts ``m0`` as a new tensor)
        m0c = models.m0.clone()
        kp = np.array([prm.k_px], dtype=Pf.numpy().dtype)[0]
        lut = fits_jit._final_merge_kernel(
            pa0.numpy(), pb0.numpy(), inv_o.numpy(), O0.numpy(), O1.numpy(), cnt_o.numpy(), Pf.contiguous().numpy(),
            Lf.contiguous().numpy(), sig.reshape(-1).contiguous().numpy(), m0c.numpy(), models.m1.numpy(), models.m2.numpy(),
            models.n.numpy(), models.d.numpy(), models.o.numpy(), models.s.numpy(), *nargs, float(prm.alpha_th), float(prm.k_rms),
            float(prm.k_merge), float(prm.k_px), kp, float(prm.s_th), float(prm.k_step), int(inner), int(max_rounds))
        models.m0 = m0c
        return torch.from_numpy(lut)
    for _ in range(max_rounds):
        a_o, b_o = lut[O0], lut[O1]
        live = a_o != b_o  # original edges still between two merged segments
        if not bool(live.any()):
            break
        lo, hi = torch.minimum(a_o, b_o), torch.maximum(a_o, b_o)
        uk, inv_e = torch.unique(torch.where(live, lo * R + hi, torch.full_like(lo, -1)), return_inverse=True)
        if not bool(live.all()):  # key -1 (the dead edges) is the first
            uk, inv_e = uk[1:], inv_e - 1
        cnt = torch.zeros(uk.shape[0], dtype=cnt_o.dtype, device=dev).index_add_(0, inv_e.clamp_min(0)[live], cnt_o[live])
        E0, E1 = uk // R, uk % R
        ep = (models.m0[E0] > 0) & (models.m0[E1] > 0)
        m0, m1, m2 = models.m0, models.m1, models.m2
        rn, rd, rmu, rlam = plane_from_moments(m0, m1, m2)
        rrms = rlam[:, 0].sqrt()
        rsig = noise(rmu[:, 2]) * cos_incidence(rn, rmu)
        dn = rsig / (m0 * rlam[:, 1]).clamp_min(1e-18).sqrt()
        th = (3.0 * (dn[E0] ** 2 + dn[E1] ** 2).sqrt() + math.radians(2.0)).clamp(max=prm.alpha_th)
        normal_ok = (rn[E0] * rn[E1]).sum(-1).abs() >= torch.cos(th)
        nrm, d, mu, lam = plane_from_moments(m0[E0] + m0[E1], m1[E0] + m1[E1], m2[E0] + m2[E1])
        rms = lam[:, 0].sqrt()
        usig = noise(mu[:, 2]) * cos_incidence(nrm, mu)
        worse = torch.minimum(torch.maximum(rrms[E0], rrms[E1]), prm.k_rms * usig)
        plane_ok = rms <= torch.maximum(prm.k_rms * usig, prm.k_merge * worse)
        # or: not much worse than the worse part, and the parts offset by no more than k_px sigma
        na, nb = m0[E0], m0[E1]
        extra = ((na + nb) * lam[:, 0] - na * rlam[E0, 0] - nb * rlam[E1, 0]) / (na * nb / (na + nb).clamp_min(1e-12)).clamp_min(1e-12)
        offset_ok = (extra <= (prm.k_px * usig) ** 2) & (rms <= prm.k_merge * torch.minimum(torch.maximum(rrms[E0], rrms[E1]), 2 * prm.k_rms * usig))
        plane_ok = plane_ok | offset_ok
        normal_ok = normal_ok | ((plane_ok) & ((rn[E0] * rn[E1]).sum(-1).abs() >= math.cos(prm.alpha_th)))
        ep = ep & plane_ok & normal_ok  # the cheap edge tests first: pixel pairs of candidates only
        if not bool(ep.any()):
            break
        # every pair's edge in this round, -1 where its edge is merged or failed the edge tests
        e_o = torch.where(live & ep[inv_e.clamp_min(0)], inv_e, torch.full_like(inv_e, -1))
        nt, dt_ = nrm.to(Pf.dtype), d.to(Pf.dtype)
        if compiled:  # the same tests, one compiled pass over all pairs (those of edge -1 skipped)
            pa, pb, inv = pa0, pb0, lut_take(e_o, inv_o)
            kp = np.array([prm.k_px], dtype=Pf.numpy().dtype)[0]
            smooth = torch.from_numpy(_rk._smooth_pairs_kernel(
                pa.numpy(), pb.numpy(), inv.numpy(), Pf.numpy(), Lf.numpy(), sig.reshape(-1).numpy(), nt.numpy(), dt_.numpy(),
                rms.to(Pf.dtype).numpy(), kp, int(inner), int(E0.shape[0])))
        else:
            inv = e_o[inv_o]
            keep = inv >= 0
            pa, pb, inv = pa0[keep], pb0[keep], inv[keep]
            smooth = _smooth_pairs(pa, pb, inv, Pf, Lf, sig, nt, dt_, rms, prm.k_px, inner, int(E0.shape[0]), H * W)
        acc = ep & (smooth / cnt.double() > prm.s_th)
        if prm.k_step > 0 and bool(acc.any()):  # parallel faces a step apart stay apart (border_step)
            acc &= ~border_step(Pf, Lf, lut, pa, pb, inv, E0.shape[0], rn, rd, H * W, inner,
                                prm.k_step * torch.maximum(usig, torch.maximum(rrms[E0], rrms[E1])))
        if not bool(acc.any()):
            break
        score = rms / (prm.k_rms * usig).clamp_min(1e-12)
        for attempt in range(2):
            nc, comp_t = _rk.edge_components(E0[acc], E1[acc], R)
            c0 = torch.zeros(nc, dtype=torch.float64, device=dev).index_add_(0, comp_t, m0)
            c1 = torch.zeros(nc, 3, dtype=torch.float64, device=dev).index_add_(0, comp_t, m1)
            c2 = torch.zeros(nc, 3, 3, dtype=torch.float64, device=dev).index_add_(0, comp_t, m2)
            cn_, cd_, cmu_, clam = plane_from_moments(c0, c1, c2)
            csig = noise(cmu_[:, 2]) * cos_incidence(cn_, cmu_)
            cworst = torch.zeros(nc, dtype=torch.float64, device=dev).scatter_reduce_(0, comp_t, rrms, "amax", include_self=True)
            csize = torch.bincount(comp_t, minlength=nc)
            cok = (csize > 1) & (clam[:, 0].sqrt() <= torch.maximum(prm.k_rms * csig, prm.k_merge * torch.minimum(cworst, prm.k_rms * csig)))
            # the offset test of the pairs on the whole component (extra residual over its parts)
            crss = torch.zeros(nc, dtype=torch.float64, device=dev).index_add_(0, comp_t, m0 * rlam[:, 0])
            cmax = torch.zeros(nc, dtype=torch.float64, device=dev).scatter_reduce_(0, comp_t, m0, "amax", include_self=True)
            neff = ((c0 - cmax) * cmax / c0.clamp_min(1e-12)).clamp_min(1e-12)
            cok = cok | ((csize > 1) & ((c0 * clam[:, 0] - crss) / neff <= (prm.k_px * csig) ** 2)
                         & (clam[:, 0].sqrt() <= prm.k_merge * torch.minimum(cworst, 2 * prm.k_rms * csig)))
            if bool(cok.all() | (csize <= 1).all()) or attempt == 1:
                break
            # chains that are not one plane as a whole: keep the good components, and in the others
            # only the mutually best pairs (each pair passed the tests on its own)
            bad_c = (~cok) & (csize > 1)
            in_bad = bad_c[comp_t[E0]]
            acc = (acc & ~in_bad) | _mutual_best(E0, E1, acc & in_bad, score, R)
        if not bool(cok.any()):
            break
        # the representative of every good component: its lowest id; refit its model from the sums
        ids = torch.arange(R, device=dev)
        rep = torch.full((nc,), R, dtype=torch.long, device=dev).scatter_reduce_(0, comp_t, ids, "amin")
        target = torch.where(cok[comp_t], rep[comp_t], ids)
        r_ok = torch.nonzero(cok).squeeze(1)
        t = rep[r_ok]
        models.m0[t], models.m1[t], models.m2[t] = c0[r_ok], c1[r_ok], c2[r_ok]
        models.n[t], models.d[t], models.o[t] = cn_[r_ok], cd_[r_ok], cmu_[r_ok]
        models.s[t] = clam[r_ok, 0].sqrt()
        gone = target != ids
        models.m0 = torch.where(gone, torch.zeros_like(models.m0), models.m0)  # merged away: unused
        lut = target[lut]
    return lut


def border_step(Pf: Tensor, Lf: Tensor, lut: Tensor, pa: Tensor, pb: Tensor, inv: Tensor, E: int, rn: Tensor, rd: Tensor,
                N: int, inner: int, tol: Tensor) -> Tensor:
    """Step test of touching plane segments at their border: ``(E,)`` True where the two parts are
    offset by more than ``tol (E,)`` (m) where they meet.

    For every border pixel pair ``(pa, pb)`` (``pa`` of segment ``A = lut[Lf[pa]]``, ``pb`` of ``B``;
    edge ``inv``), the points one to ``inner`` pixels inside each segment along the pair's direction
    (those still of the segment) are measured against the *other* part's plane (``rn``, ``rd`` by
    merged id, normals towards the camera): ``s_AB`` = mean signed distance of B's border band to
    plane A, ``s_BA`` that of A's band to plane B. Where the surface is continuous, both bands lie
    on both planes up to the noise (a slightly bent face: its parts' planes meet at the border; a
    crease: both distances have the same sign and cancel); where B stands a step ``delta`` in front
    of A, ``s_AB = +delta`` and ``s_BA = -delta``. The step is ``(s_AB - s_BA) / 2``, a mean over the
    whole border (its noise ``sigma / sqrt(pixels)`` is far below the per-pixel noise: a 2 cm step
    is ~3 pixel noise widths at 2 m of Kinect, and the parts' union can still be one plane within
    the noise). A step needs the two distances of opposite signs (a crease gives one sign, and so
    does a narrow strip whose plane is tilted about its long axis); ``(s_AB - s_BA) / 2`` is
    compared with ``tol``. Border bands: ``1..inner`` pixels inside (the border pixels themselves
    were assigned to the plane they fit better, which biases them towards the other face)."""
    from . import rings as _rk

    if Pf.device.type == "cpu" and _rk.available():  # the same sums, one compiled pass
        s_hl, c_hl, s_lh, c_lh = (torch.from_numpy(x) for x in _rk._border_step_kernel(
            Pf.contiguous().numpy(), Lf.contiguous().numpy(), lut.contiguous().numpy(), pa.numpy(), pb.numpy(), inv.numpy(), int(E),
            rn.to(Pf.dtype).contiguous().numpy(), rd.to(Pf.dtype).contiguous().numpy(), int(max(1, inner))))
    else:
        keep = inv >= 0  # pairs of edge -1 are not tested
        if not bool(keep.all()):
            pa, pb, inv = pa[keep], pb[keep], inv[keep]
        la = lut[Lf[pa]]
        lb = lut[Lf[pb]]
        flip = la > lb  # per pair, A = the edge's lower id (the step's sign follows the orientation)
        st = pb - pa
        dt = Pf.dtype
        s_hl = torch.zeros(E, dtype=torch.float64, device=Lf.device)  # higher id's band to the lower's plane
        s_lh = torch.zeros_like(s_hl)
        c_hl = torch.zeros_like(s_hl)
        c_lh = torch.zeros_like(s_hl)
        na, nb = rn.to(dt)[la], rn.to(dt)[lb]
        da, db = rd.to(dt)[la], rd.to(dt)[lb]
        for k in range(1, max(1, inner) + 1):
            qa, qb = (pa - k * st).clamp(0, N - 1), (pb + k * st).clamp(0, N - 1)
            ok_a = (Lf[qa] == Lf[pa]).double()
            ok_b = (Lf[qb] == Lf[pb]).double()
            r_ab = ((Pf[:, qb].T * na).sum(-1) + da).double() * ok_b  # B's band to plane A
            r_ba = ((Pf[:, qa].T * nb).sum(-1) + db).double() * ok_a  # A's band to plane B
            s_hl.index_add_(0, inv, torch.where(flip, r_ba, r_ab))
            c_hl.index_add_(0, inv, torch.where(flip, ok_a, ok_b))
            s_lh.index_add_(0, inv, torch.where(flip, r_ab, r_ba))
            c_lh.index_add_(0, inv, torch.where(flip, ok_b, ok_a))
    a, b = s_hl / c_hl.clamp_min(1), s_lh / c_lh.clamp_min(1)
    # a step: the bands lie on opposite sides of each other's plane (a crease gives one sign)
    return (a * b < 0) & ((a - b).abs() * 0.5 > tol)
