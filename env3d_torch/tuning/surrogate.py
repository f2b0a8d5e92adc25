"""Differentiable surrogate of the GRG threshold decisions, for gradient-based threshold tuning.

The hard segmenter (:func:`env3d_torch.segment`) makes yes/no decisions with thresholds:
a block is planar when its RMS plane residual is within ``k_rms`` noise units; two neighbouring
parts merge when their normals agree within ``alpha_th``, the union plane still fits within
``k_rms`` (or ``k_merge`` times the worse part), and the share of their border pixel pairs that
fit the union plane within ``k_px`` noise units exceeds ``s_th``; segments smaller than ``s_min``
pixels are dropped. The score (Hoover correct rate) is a step function of the thresholds, so a
search needs many full segmentations.

This module relaxes those decisions on the segmenter's own block grid (the ``cell x cell``
blocks of :func:`~env3d_torch.segmentation.cells.cell_stats`, scaled like GRG's
:func:`~env3d_torch.segmentation.grg.scaled_cell`), with the data-driven noise model of the
frame (:func:`~env3d_torch.segmentation.cells.estimate_noise`). Every statistic the decisions
compare against a threshold is computed **once** per labelled scene (no threshold enters them):

* per block ``i``: ``rr_i = rms_i / sigma_i`` (noise units), its majority ground-truth region and
  purity;
* per 4-neighbour block pair ``(i, j)``: the normal angle, the union plane's RMS in noise units
  ``ru_ij`` and, for every pixel pair across the shared border, the larger of the two pixels'
  distances to the union plane in noise units ``e_ijk``; and whether the border is depth-continuous
  (the curved-surface path, fixed).

The soft decisions are sigmoids of (threshold - statistic) / temperature:

``planar_i = s((k_rms - rr_i) / t_r)``,
``share_ij = mean_k s((k_px - e_ijk) / t_d)``,
``merge_ij = planar_i planar_j s((alpha_th - angle_ij) / t_a)
s((max(k_rms, k_merge max(rr_i, rr_j)) - ru_ij) / t_r) s((share_ij - s_th) / t_s)
+ (planar_i (1 - planar_j) + (1 - planar_i) planar_j) share_ij
+ (1 - planar_i)(1 - planar_j) continuous_ij`` (two planar blocks merge as segments; a non-planar
block next to a planar one is grown into it pixel by pixel; two non-planar blocks join in the
curved-surface stage).

A soft Hoover correct rate scores them against the ground truth: a GT region ``g`` is correct
when its internal block pairs merge (``in_g``, purity-weighted mean of ``merge`` over them; a
square-grid graph stays connected above a bond share of about 0.5, so coverage is taken as
``s((in_g - 0.6) / 0.08 t)``), it does not merge with a neighbouring region (``1 - leak_g =
prod_h (1 - leak_gh)``, with ``leak_gh`` the same three soft tests on the two *regions*: the
angle of their plane normals, the RMS of their union plane and the share of their border pixel
pairs within ``k_px`` of it, as GRG's segment merge compares whole segments) and its expected
segment size ``n_g in_g`` passes ``s_min``; two regions that are both non-planar (region plane
RMS above ``k_rms``) with a depth-continuous border join too (GRG's curved-surface stage takes
connected components of the pixels no plane explains):

``score = (1 / #GT regions) sum_g s((in_g - 0.6) / 0.08t) (1 - leak_g) s((n_g in_g - s_min) / t_m)``.

Thresholds are optimised inside the search box of ``tune.space`` (a logistic map of free
parameters) by Adam on ``-log(score)`` with the temperature annealed from ``temperature`` to
``final_temperature``; the points of the trajectory at ``checkpoints`` evenly spaced steps are
then scored with the **hard** segmenter on the tuning scenes, and the best one is the answer.
Only ``alpha_th``, ``s_th``, ``k_rms``, ``k_px`` and ``s_min`` have a relaxation; other keys of
the space keep their start values.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

__all__ = ["SceneFeatures", "scene_features", "soft_score", "tune_surrogate", "SURROGATE_KEYS"]

#: threshold names (segment() keywords) with a soft relaxation
SURROGATE_KEYS = ("alpha_th", "s_th", "k_rms", "k_px", "s_min")
#: base temperatures per threshold (units of the threshold: rad, share, noise units, noise units, px)
_TAU = {"alpha_th": 0.03, "s_th": 0.03, "k_rms": 0.25, "k_px": 0.25, "s_min": 25.0}
_COVER = 0.6  # internal merge share above which a region counts as covered (bond percolation ~0.5)


@dataclass
class SceneFeatures:
    """Threshold-free statistics of one labelled scene (all float64 / int64 tensors).

    ``rr (C,)`` block RMS in noise units of the ``C`` usable blocks; ``pi, pj (E,)`` block indices
    of the ``E`` neighbour pairs; ``angle (E,)`` rad; ``ru (E,)`` union RMS in noise units;
    ``e (E, c)`` border pixel-pair distances to the union plane in noise units (``inf`` where a pixel
    is invalid); ``cont (E,)`` share of depth-continuous border pixel pairs; ``w (E,)`` purity
    weight; ``same (E,)`` bool, both blocks in the same GT region; ``rg (E,)``, ``rh (E,)`` the
    regions (compact index) of the two blocks; ``n_g (G,)`` pixel count of every GT region;
    ``G`` number of GT regions (the Hoover denominator).
    """

    rr: Tensor
    pi: Tensor
    pj: Tensor
    angle: Tensor
    ru: Tensor
    e: Tensor
    cont: Tensor
    w: Tensor
    same: Tensor
    rg: Tensor
    rh: Tensor
    n_g: Tensor
    G: int
    # region level (pairs of adjacent GT regions): what the segment merge of GRG tests
    qa: Tensor | None = None  # (Q,) region index of each pair's first region
    qb: Tensor | None = None  # (Q,) second region
    q_angle: Tensor | None = None  # (Q,) angle between the regions' plane normals (rad)
    q_ru: Tensor | None = None  # (Q,) RMS of the union plane in noise units
    q_worse: Tensor | None = None  # (Q,) the worse region's RMS in noise units
    q_e: Tensor | None = None  # (K,) border pixel pairs: distance to the union plane in noise units
    q_k: Tensor | None = None  # (K,) pair index of each border pixel pair
    g_rr: Tensor | None = None  # (G,) RMS of each region's plane fit in noise units


def scene_features(frames, gt_labels: np.ndarray | Tensor, ignore_below: int = 10, *, cell: int = 10,
                   sigma_a: float = 1.425e-3, sigma_0: float = 2.0e-4, jump_k: float = 8.0,
                   min_fill: float = 0.75) -> SceneFeatures:
    """Statistics of one frame (``B = 1``) and its ``(H, W)`` GT label image that the soft decisions
    compare against thresholds (see the module docstring). ``cell`` (px at 640x480), ``sigma_a``,
    ``sigma_0``, ``jump_k`` as in :func:`env3d_torch.segment`; ``gt`` labels below ``ignore_below``
    are not regions."""
    from ..camera import unproject
    from ..segmentation.cells import cell_stats, cos_incidence, estimate_noise, sym3_eig
    from ..segmentation.grg import scaled_cell

    if frames.B != 1:
        raise ValueError(f"frames must hold one frame, got batch size {frames.B}")
    H, W = frames.H, frames.W
    gt = torch.as_tensor(np.asarray(gt_labels) if not torch.is_tensor(gt_labels) else gt_labels).long().cpu()
    if tuple(gt.shape) != (H, W):
        raise ValueError(f"gt_labels must have shape ({H}, {W}), got {tuple(gt.shape)}")
    with torch.no_grad():
        P = unproject(frames)[0].double().cpu()  # (3, H, W)
        V = frames.valid[0, 0].cpu()
        c = scaled_cell(int(cell), H, W)
        st = cell_stats(P[None], V[None, None], c, min_fill=min_fill)
        noise = estimate_noise(st, 0, sigma_a, sigma_0)
        Hc, Wc = st.n.shape[1:]
        mu, nrm, cov, n = st.mu[0], st.normal[0], st.cov[0], st.n[0]
        sig = noise(mu[..., 2]) * cos_incidence(nrm, mu)
        ok = st.ok[0]
        rr = st.rms[0] / sig.clamp_min(1e-12)
        # GT: compact region index of every labelled, valid pixel; majority region per block
        lab = torch.where(V & (gt >= ignore_below), gt, torch.full_like(gt, -1))
        ids, inv = torch.unique(lab, return_inverse=True)
        has_neg = bool((ids < 0).any())
        reg = inv - int(has_neg)  # -1 = no region
        G = int(ids.numel()) - int(has_neg)
        n_g = torch.bincount(reg[reg >= 0], minlength=max(G, 1))[:G].double()
        Hp, Wp = Hc * c, Wc * c
        regp = torch.full((Hp, Wp), -1, dtype=torch.long)
        regp[:H, :W] = reg
        cidx = (torch.arange(Hp)[:, None] // c) * Wc + torch.arange(Wp)[None, :] // c
        m = regp >= 0
        Gs = max(G, 1)
        cnt = torch.bincount(cidx[m] * Gs + regp[m], minlength=Hc * Wc * Gs).view(Hc * Wc, Gs).double()
        best, breg = cnt.max(1)
        nval = n.reshape(-1).clamp_min(1)
        pur = best / nval
        blk_ok = ok.reshape(-1) & (best > 0)
        # padded pixel arrays for the border pixel pairs
        Pp = torch.zeros(3, Hp, Wp, dtype=torch.float64)
        Pp[:, :H, :W] = P
        Vp = torch.zeros(Hp, Wp, dtype=torch.bool)
        Vp[:H, :W] = V
        sp = noise(Pp[2].clamp_min(1e-3))
        if not torch.is_tensor(sp) or sp.dim() == 0:
            sp = torch.as_tensor(sp, dtype=torch.float64).expand(Hp, Wp)
        fx = float(frames.K[0, 0, 0])
        pairs = []
        k = torch.arange(c)
        for dy, dx in ((0, 1), (1, 0)):
            r0, q0 = torch.meshgrid(torch.arange(Hc - dy), torch.arange(Wc - dx), indexing="ij")
            i = (r0 * Wc + q0).reshape(-1)
            j = ((r0 + dy) * Wc + q0 + dx).reshape(-1)
            if dx:  # vertical border: column c*(q+1)-1 | c*(q+1), rows r*c + k
                ya = r0.reshape(-1, 1) * c + k
                xa = (q0.reshape(-1, 1) + 1) * c - 1 + 0 * k
                yb, xb = ya, xa + 1
            else:  # horizontal border
                xa = q0.reshape(-1, 1) * c + k
                ya = (r0.reshape(-1, 1) + 1) * c - 1 + 0 * k
                xb, yb = xa, ya + 1
            pairs.append((i, j, ya, xa, yb, xb))
        i = torch.cat([p[0] for p in pairs])
        j = torch.cat([p[1] for p in pairs])
        ya, xa, yb, xb = (torch.cat([p[t] for p in pairs]) for t in range(2, 6))
        keep = blk_ok[i] & blk_ok[j]
        i, j, ya, xa, yb, xb = i[keep], j[keep], ya[keep], xa[keep], yb[keep], xb[keep]
        muf, nf, covf, nrmf, sigf = mu.reshape(-1, 3), n.reshape(-1), cov.reshape(-1, 3, 3), nrm.reshape(-1, 3), sig.reshape(-1)
        angle = torch.acos((nrmf[i] * nrmf[j]).sum(-1).abs().clamp(max=1.0))
        nu = nf[i] + nf[j]
        mu_u = (nf[i, None] * muf[i] + nf[j, None] * muf[j]) / nu[:, None]
        S2 = (nf[i, None, None] * (covf[i] + muf[i, :, None] * muf[i, None, :])
              + nf[j, None, None] * (covf[j] + muf[j, :, None] * muf[j, None, :])) / nu[:, None, None]
        cu = S2 - mu_u[:, :, None] * mu_u[:, None, :]
        lam_u, n_u = sym3_eig(cu)
        rms_u = lam_u[:, 0].clamp_min(0).sqrt()
        sig_u = torch.maximum(sigf[i], sigf[j])
        ru = rms_u / sig_u.clamp_min(1e-12)
        pa = Pp[:, ya, xa].permute(1, 2, 0)  # (E, c, 3)
        pb = Pp[:, yb, xb].permute(1, 2, 0)
        va, vb = Vp[ya, xa], Vp[yb, xb]
        tol = torch.maximum(torch.maximum(sp[ya, xa], sp[yb, xb]), rms_u[:, None])
        da = ((pa - mu_u[:, None]) * n_u[:, None]).sum(-1).abs()
        db = ((pb - mu_u[:, None]) * n_u[:, None]).sum(-1).abs()
        e = torch.maximum(da, db) / tol.clamp_min(1e-12)
        e = torch.where(va & vb, e, torch.full_like(e, math.inf))
        za, zb = pa[..., 2], pb[..., 2]
        jump = jump_k * torch.minimum(za, zb) / fx + 6.0 * torch.maximum(sp[ya, xa], sp[yb, xb])
        cont_k = (va & vb & ((za - zb).abs() <= jump)).double()
        cont = cont_k.sum(1) / (va & vb).double().sum(1).clamp_min(1)
        # compact block index over the usable blocks
        used = torch.zeros(Hc * Wc, dtype=torch.bool)
        used[i] = True
        used[j] = True
        cmap = torch.cumsum(used.long(), 0) - 1
        rr_c = rr.reshape(-1)[used]
        rg, rh = breg[i], breg[j]
        reg_feats = _region_pairs(P, V, reg, G, noise, jump_k, fx) if G > 1 else {}
        return SceneFeatures(rr=rr_c, pi=cmap[i], pj=cmap[j], angle=angle, ru=ru, e=e, cont=cont,
                             w=pur[i] * pur[j], same=rg == rh, rg=rg, rh=rh, n_g=n_g, G=G, **reg_feats)


def _region_pairs(P: Tensor, V: Tensor, reg: Tensor, G: int, noise, jump_k: float, fx: float) -> dict:
    """Region-level statistics of the adjacent GT region pairs (the segment merge of GRG compares
    whole segments: normal angle, union plane RMS, share of border pixel pairs on the union plane)."""
    from ..segmentation.cells import cos_incidence, sym3_eig

    H, W = reg.shape
    X = P.permute(1, 2, 0).reshape(-1, 3)
    rf = reg.reshape(-1)
    ok = rf >= 0
    idx, Xo = rf[ok], X[ok]
    n = torch.zeros(G, dtype=torch.float64).index_add(0, idx, torch.ones_like(Xo[:, 0]))
    s1 = torch.zeros(G, 3, dtype=torch.float64).index_add(0, idx, Xo)
    s2 = torch.zeros(G, 9, dtype=torch.float64).index_add(0, idx, (Xo[:, :, None] * Xo[:, None, :]).reshape(-1, 9)).view(G, 3, 3)

    def plane(nn, m1, m2):
        mu = m1 / nn.clamp_min(1)[..., None]
        C = m2 / nn.clamp_min(1)[..., None, None] - mu[..., :, None] * mu[..., None, :]
        lam, v = sym3_eig(C)
        # fewer than 3 points with depth (a region the noisy frame lost): no plane; rms 0 and the
        # viewing axis instead of the solver's NaN (a zero scatter)
        few = (nn < 3)[..., None]
        lam = torch.where(few, torch.zeros_like(lam), lam)
        v = torch.where(few, torch.tensor([0.0, 0.0, 1.0], dtype=v.dtype, device=v.device).expand_as(v), v)
        sig = noise(mu[..., 2].clamp_min(1e-3)) * cos_incidence(v, mu)
        return mu, v, lam[..., 0].clamp_min(0).sqrt(), sig

    mu_g, n_gv, rms_g, sig_g = plane(n, s1, s2)
    rr_g = rms_g / sig_g.clamp_min(1e-12)
    # 4-neighbour pixel pairs across region borders (depth-continuous ones: a jump separates segments)
    pa, pb = [], []
    lin = torch.arange(H * W).view(H, W)
    for a_, b_ in ((lin[:, :-1], lin[:, 1:]), (lin[:-1, :], lin[1:, :])):
        a_, b_ = a_.reshape(-1), b_.reshape(-1)
        m = (rf[a_] >= 0) & (rf[b_] >= 0) & (rf[a_] != rf[b_])
        pa.append(a_[m])
        pb.append(b_[m])
    pa, pb = torch.cat(pa), torch.cat(pb)
    za, zb = X[pa, 2], X[pb, 2]
    sp_a, sp_b = noise(za.clamp_min(1e-3)), noise(zb.clamp_min(1e-3))
    cont = (za - zb).abs() <= jump_k * torch.minimum(za, zb) / fx + 6.0 * torch.maximum(sp_a, sp_b)
    pa, pb, sp_a, sp_b = pa[cont], pb[cont], sp_a[cont], sp_b[cont]
    if pa.numel() == 0:
        return {}
    ga, gb = torch.minimum(rf[pa], rf[pb]), torch.maximum(rf[pa], rf[pb])
    pkey, q_k = torch.unique(ga * G + gb, return_inverse=True)
    qa, qb = pkey // G, pkey % G
    mu_u, n_u, rms_u, _ = plane(n[qa] + n[qb], s1[qa] + s1[qb], s2[qa] + s2[qb])
    sig_u = torch.maximum(sig_g[qa], sig_g[qb])
    q_angle = torch.acos((n_gv[qa] * n_gv[qb]).sum(-1).abs().clamp(max=1.0))
    tol = torch.maximum(torch.maximum(sp_a, sp_b), rms_u[q_k])
    da = ((X[pa] - mu_u[q_k]) * n_u[q_k]).sum(-1).abs()
    db = ((X[pb] - mu_u[q_k]) * n_u[q_k]).sum(-1).abs()
    return dict(qa=qa, qb=qb, q_angle=q_angle, q_ru=rms_u / sig_u.clamp_min(1e-12),
                q_worse=torch.maximum(rr_g[qa], rr_g[qb]), q_e=torch.maximum(da, db) / tol.clamp_min(1e-12), q_k=q_k,
                g_rr=rr_g)


def _k_merge_default() -> float:
    from ..segmentation.grg import GRGParams

    return float(GRGParams().k_merge)


def soft_score(f: SceneFeatures, th: dict[str, Tensor], temperature: float | Tensor = 1.0,
               k_merge: float | None = None) -> tuple[Tensor, Tensor]:
    """Soft Hoover correct rate of one scene for thresholds ``th`` (0-dim tensors keyed by
    :data:`SURROGATE_KEYS`), differentiable w.r.t. them. Returns ``(score, correct_g (G,))``.
    ``temperature`` scales every sigmoid's width (base widths: ``alpha_th`` 0.03 rad, ``s_th`` 0.03,
    ``k_rms``/``k_px`` 0.25 noise units, ``s_min`` 25 px)."""
    dt = th["alpha_th"].dtype
    t = temperature
    km = _k_merge_default() if k_merge is None else float(k_merge)
    sg = torch.sigmoid
    k_rms, k_px = th["k_rms"], th["k_px"]
    planar = sg((k_rms - f.rr.to(dt)) / (_TAU["k_rms"] * t))
    Pi, Pj = planar[f.pi], planar[f.pj]
    worse = torch.maximum(f.rr[f.pi], f.rr[f.pj]).to(dt)
    fit_th = torch.maximum(k_rms.expand_as(worse), km * torch.minimum(worse, k_rms.expand_as(worse)))
    ok_fit = sg((fit_th - f.ru.to(dt)) / (_TAU["k_rms"] * t))
    ok_ang = sg((th["alpha_th"] - f.angle.to(dt)) / (_TAU["alpha_th"] * t))
    e = f.e.to(dt)
    fin = torch.isfinite(e)
    sm = torch.where(fin, sg((k_px - torch.where(fin, e, torch.zeros_like(e))) / (_TAU["k_px"] * t)), torch.zeros_like(e))
    share = sm.sum(1) / fin.to(dt).sum(1).clamp_min(1)
    ok_share = sg((share - th["s_th"]) / (_TAU["s_th"] * t))
    curved = ((1 - Pi) * (1 - Pj) * f.cont.to(dt)).clamp(0.0, 1.0 - 1e-9)
    # a non-planar block next to a planar one is taken over pixel by pixel (GRG's pixel stages grow
    # plane segments by pixels within k_px noise units of the plane): the share of fitting border pairs
    mixed = (Pi * (1 - Pj) + (1 - Pi) * Pj) * share
    merge = (Pi * Pj * ok_ang * ok_fit * ok_share + mixed + curved).clamp(0.0, 1.0 - 1e-9)
    G = f.G
    if G == 0:
        z = th["alpha_th"] * 0
        return z, z.new_zeros(0)
    w = f.w.to(dt)
    same = f.same
    win = torch.where(same, w, torch.zeros_like(w))
    num = torch.zeros(G, dtype=dt).index_add(0, f.rg, win * merge)
    den = torch.zeros(G, dtype=dt).index_add(0, f.rg, win)
    in_g = num / den.clamp_min(1e-12)
    # leakage: a merge of the region with a neighbour (region-level test of the GRG segment merge:
    # normals within alpha_th, union plane within k_rms / k_merge, border share on the union plane > s_th)
    log_keep = torch.zeros(G, dtype=dt)
    if f.qa is not None and f.qa.numel():
        Q = f.qa.shape[0]
        q_fit_th = torch.maximum(k_rms.expand(Q), km * torch.minimum(f.q_worse.to(dt), k_rms.expand(Q)))
        q_ok_fit = sg((q_fit_th - f.q_ru.to(dt)) / (_TAU["k_rms"] * t))
        q_ok_ang = sg((th["alpha_th"] - f.q_angle.to(dt)) / (_TAU["alpha_th"] * t))
        q_sm = sg((k_px - f.q_e.to(dt)) / (_TAU["k_px"] * t))
        q_share = torch.zeros(Q, dtype=dt).index_add(0, f.q_k, q_sm) / torch.bincount(f.q_k, minlength=Q).to(dt).clamp_min(1)
        q_ok_share = sg((q_share - th["s_th"]) / (_TAU["s_th"] * t))
        # curved path: two non-planar regions with a depth-continuous border form one component
        Pg = sg((k_rms - f.g_rr.to(dt)) / (_TAU["k_rms"] * t))
        q_curved = (1 - Pg[f.qa]) * (1 - Pg[f.qb])
        leak = (q_ok_ang * q_ok_fit * q_ok_share + q_curved).clamp(0.0, 1.0 - 1e-9)
        lq = torch.log1p(-leak)
        log_keep = log_keep.index_add(0, f.qa, lq).index_add(0, f.qb, lq)
    cover = sg((in_g - _COVER) / (0.08 * t))
    size_ok = sg((f.n_g.to(dt) * in_g - th["s_min"]) / (_TAU["s_min"] * t))
    correct = torch.where(den > 0, cover * torch.exp(log_keep) * size_ok, torch.zeros_like(in_g))
    return correct.sum() / G, correct


def _box(space: dict, key: str, default: tuple[float, float]) -> tuple[float, float]:
    for k, v in space.items():
        if str(k).split(".")[-1] == key:
            return float(v[0]), float(v[1])
    return default


_DEFAULT_BOX = {"alpha_th": (0.05, 1.2), "s_th": (0.3, 0.995), "k_rms": (0.5, 5.0), "k_px": (0.5, 8.0), "s_min": (10.0, 600.0)}


def tune_surrogate(
    features: Sequence[SceneFeatures],
    start: dict[str, float],
    space: dict | None = None,
    *,
    steps: int = 120,
    lr: float = 0.15,
    temperature: float = 3.0,
    final_temperature: float = 0.5,
    checkpoints: int = 4,
    hard_score: Callable[[dict[str, float]], float] | None = None,
    k_merge: float | None = None,
    dtype: torch.dtype = torch.float64,
) -> dict:
    """Optimise the GRG thresholds by gradient ascent on the mean soft score over ``features``.

    Args:
        features: one :class:`SceneFeatures` per tuning scene (:func:`scene_features`).
        start: initial thresholds, keyed by threshold name or dotted config key
            (``segmentation.alpha_th``); keys without a relaxation are returned unchanged.
        space: search box ``{key: [low, high]}`` (dotted or plain keys); thresholds stay inside it.
        steps: Adam steps; lr: Adam learning rate on the box's logit coordinates.
        temperature, final_temperature: sigmoid width factor at the first / last step (geometric
            schedule).
        checkpoints: number of evenly spaced trajectory points (the last one included) scored by
            ``hard_score``; the best of them (and the start) is returned. ``0`` or no ``hard_score``:
            the last point is returned.
        hard_score: ``params -> score`` with the real segmenter (e.g. on the tuning scenes).
        k_merge: GRG ``k_merge`` (default: the segmenter's).

    Returns:
        dict with ``params`` (best thresholds, same key style as ``start``), ``score`` (its hard
        score, or ``None``), ``soft_start``, ``soft_final``, ``history`` (list of
        ``{step, soft_score, params}``), ``checkpoints`` (list of ``{step, soft_score, score, params}``)
        and ``seconds``.
    """
    t0 = time.perf_counter()
    space = dict(space or {})
    steps = int(steps)
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    if not features:
        raise ValueError("features must hold at least one scene")
    name_of = {k: str(k).split(".")[-1] for k in start}
    keys = [k for k in start if name_of[k] in SURROGATE_KEYS]
    boxes = {name_of[k]: _box(space, name_of[k], _DEFAULT_BOX[name_of[k]]) for k in keys}
    fixed = {n: float(v) for n, v in (("alpha_th", 0.611), ("s_th", 0.873), ("k_rms", 2.0), ("k_px", 3.0), ("s_min", 150.0))}
    for k in keys:
        fixed[name_of[k]] = float(start[k])
    free = {}
    for k in keys:
        n = name_of[k]
        lo, hi = boxes[n]
        y = (min(max(float(start[k]), lo), hi) - lo) / (hi - lo)
        y = min(max(y, 1e-3), 1 - 1e-3)
        free[n] = torch.tensor(math.log(y / (1 - y)), dtype=dtype, requires_grad=True)

    def thresholds():
        th = {}
        for n in SURROGATE_KEYS:
            if n in free:
                lo, hi = boxes[n]
                th[n] = lo + (hi - lo) * torch.sigmoid(free[n])
            else:
                th[n] = torch.tensor(fixed[n], dtype=dtype)
        return th

    def to_params(th) -> dict:
        out = dict(start)
        for k in keys:
            v = float(th[name_of[k]])
            out[k] = int(round(v)) if isinstance(start[k], int) and not isinstance(start[k], bool) else v
        return out

    def mean_soft(th, t):
        return torch.stack([soft_score(f, th, t, k_merge)[0] for f in features]).mean()

    def objective(th, t):
        # log of the mean soft score: from a poor start every soft decision is nearly "no" and the
        # score is ~1e-20; its log keeps the gradient well scaled (Adam's eps would swallow it)
        sc = mean_soft(th, t)
        return torch.log(sc + 1e-300), sc

    opt = torch.optim.Adam(list(free.values()), lr=float(lr)) if free else None
    if opt is None:  # nothing to relax: the start is the answer
        steps = 0
    marks = sorted({max(1, round(steps * (q + 1) / checkpoints)) for q in range(checkpoints)}) if checkpoints and steps else []
    history = []
    with torch.no_grad():
        soft_start = float(mean_soft(thresholds(), final_temperature))
    snaps = []
    for s in range(steps):
        t = temperature * (final_temperature / temperature) ** (s / max(steps - 1, 1))
        th = thresholds()
        obj, sc = objective(th, t)
        opt.zero_grad()
        (-obj).backward()
        opt.step()
        if (s + 1) in marks:
            with torch.no_grad():
                th1 = thresholds()
                snaps.append({"step": s + 1, "soft_score": float(mean_soft(th1, final_temperature)), "params": to_params(th1)})
        history.append({"step": s + 1, "soft_score": float(sc.detach()), "params": to_params({n: v.detach() for n, v in th.items()})})
    with torch.no_grad():
        th_f = thresholds()
        soft_final = float(mean_soft(th_f, final_temperature))
    final = to_params(th_f)
    result = {"params": final, "score": None, "soft_start": soft_start, "soft_final": soft_final,
              "history": history, "checkpoints": snaps}
    if hard_score is not None and snaps:
        best = None
        for sn in snaps:
            sn["score"] = float(hard_score(sn["params"]))
            if best is None or sn["score"] > best["score"]:
                best = sn
        result["params"], result["score"] = best["params"], best["score"]
    result["seconds"] = time.perf_counter() - t0
    return result
