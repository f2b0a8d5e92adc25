"""GRG segmentation (Algorithm 9), parallel tensor formulation.

The source grows one segment at a time, pixel by pixel, best first (smallest angle between the
pixel normal and the segment's mean normal, 6.53), then merges segments across smooth borders
(6.54-6.55) and classifies them by the PCA of their normals. Run literally, that is a sequential
wavefront over 300k pixels (see :mod:`.reference`). Here the same ideas run as tensor stages:

1. **Cells** (CAPE/PEAC style): ``cell x cell`` pixel blocks with their point moments and a
   plane PCA (batched 3x3 eigen-decompositions). The frame's noise level is estimated from the
   block residuals: ``sigma_eff(z) = nu (sigma_0 + sigma_a z^2)``.
2. **Seeds = homogeneous areas first**: a block is *interior* when its whole 3x3 block
   neighbourhood is one plane within the noise; connected interior blocks are the seeds
   (SciPy ``ndimage.label``). This is the best-first order of the source: segments first fill
   the homogeneous areas, borders come last.
3. **Parallel growing on the block grid**: every free planar block next to a segment joins the
   neighbouring segment whose plane it fits best (normal within ``alpha_th`` of the segment mean
   normal, 6.53, and centroid within ``k_px sigma_eff`` of the plane); segment planes are refitted
   from the summed moments after every ring (the running mean of the source).
4. **Graph refinement** (:mod:`.graph`): touching segments whose union is one plane within the
   noise and whose border pairs are smooth (share ``> s_th``, 6.55) merge, to a fixed point.
5. **Pixel-level borders**: in every block on a segment border each pixel takes, among the
   segments of the 3x3 block neighbourhood, the one whose model it fits best (or none).
6. **Curved surfaces** (:mod:`.classify`): the pixels no plane explains, cut at depth jumps,
   form connected components (OpenCV); each is a small plane, a cylinder (axis from the PCA of
   its normals, radius by a seeded RANSAC circle + least squares), split by the plane stage at
   half the block size and by sequential RANSAC planes, or "other".
7. **Boundary reclamation** (:func:`_reclaim`): label propagation restricted by the
   point-to-plane distance gives border bands back to the face they lie on, in rounds between
   which the planes are refitted from their pixels (faces hidden in a segment are carved out
   after the first refit, :func:`_carve`); then the final
   refinement merge (:func:`.graph.merge_segments`) and the cylinder-strip refinement
   (:func:`.classify.merge_cylinder_strips`).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .cells import cell_prefix, estimate_noise, cos_incidence, flat_nonzero, label_sizes, relabel, unique_keys

__all__ = ["GRGParams", "grg_frames", "fast_normals", "FrameSeg", "PLANE", "CYL", "OTHER"]

PLANE, CYL, OTHER = 0, 1, 5


@dataclass
class GRGParams:
    """Thresholds of :func:`env3d_torch.segment` (see ``configs/segmentation/default.yaml``)."""

    alpha_th: float = 0.611
    s_th: float = 0.873
    d_th: float = 0.9
    s_min: int = 150
    s_min_plane: int = 150
    cell: int = 10
    k_rms: float = 2.0
    k_px: float = 3.0
    k_merge: float = 1.2
    k_fill: float = 3.0
    k_fit: float = 3.0
    eiv_var: float = 50.0
    k_step: float = 2.5
    strip_keep: float = 0.7
    strip_var: float = 10.0
    fill_iters: int = 4
    reclaim_iters: int = 8
    reclaim_refits: int = 2
    sigma_a: float = 1.425e-3
    sigma_0: float = 2e-4
    jump_k: float = 8.0
    cell_iters: int = 8
    plane_ratio: float = 0.02
    cyl_ratio: float = 0.5
    cyl_share: float = 0.9
    cyl_convex: float = 0.95
    cyl_sagitta: float = 2.0
    curved_rms_ratio: float = 0.8
    classify: bool = True
    seed: int = 0
    compile: bool | None = None
    #: "full" (planes, cylinders, other) or "planes" (no cylinder / curved-surface classification;
    #: only plane segments are returned, the rest stays unlabelled)
    mode: str = "full"
    #: components of the curved stage that are no plane (and no cylinder) are re-split at half the
    #: block size, then by sequential RANSAC planes (False: skipped; with ``mode="planes"`` the
    #: fastest path, which loses the small planes those steps find)
    resplit: bool = True
    #: segments are 4-connected regions (as region growing makes them): a segment left in several
    #: pieces of at least its minimum size becomes one segment per such piece; smaller pieces stay
    #: with its largest piece
    connected: bool = True
    #: px; pieces of one plane segment stay one segment where the plane continues between them: a
    #: path of valid pixels on the plane (within ``k_px`` noise units), each at most this far from
    #: both pieces, so across a gap at most this wide (a face seen past an occluder's end, a
    #: one-pixel gap); 0: off
    bridge_gap: int = 2
    #: two pieces are joined only when one plane fits them both: the RMS of their joint plane fit at
    #: most this times their pooled RMS
    bridge_rms: float = 1.1
    #: plane segments that hold two faces a step apart (doors before a carcass at 2-3 m) are split
    #: where the smoothed residual field is bimodal (:mod:`.layers`)
    layers: bool = True
    #: separation of the two sides (distance / RMS in the smoothed field) a layer split needs
    layer_sep: float = 4.5
    #: px; radius of the same-segment window that smooths the points for the layer split
    layer_radius: int = 2


# ------------------------------------------------------------------------------------- normals
def _box_mean(x: Tensor, w: Tensor, r: int) -> tuple[Tensor, Tensor]:
    k = 2 * r + 1
    num = torch.cat([x * w, w], 1)
    num = F.avg_pool2d(num, (1, k), stride=1, padding=(0, r))
    num = F.avg_pool2d(num, (k, 1), stride=1, padding=(r, 0))
    return num[:, :-1] / num[:, -1:].clamp_min(1e-12), num[:, -1:]


def fast_normals(points: Tensor, valid: Tensor, r: int = 3) -> tuple[Tensor, Tensor]:
    """Normals from box-smoothed points (window ``2r+1``) and central differences over ``r``.

    Args:
        points: ``(B,3,H,W)`` metres; valid: ``(B,1,H,W)`` bool.
    Returns:
        ``normals (B,3,H,W)`` towards the camera (0 where undefined) and ``ok (B,1,H,W)``.
        Differentiable w.r.t. ``points``.
    """
    w = valid.to(points.dtype)
    m, cnt = _box_mean(points, w, r)
    s = max(1, r)
    du = torch.zeros_like(m)
    dv = torch.zeros_like(m)
    du[..., :, s:-s] = m[..., :, 2 * s:] - m[..., :, : -2 * s]
    dv[..., s:-s, :] = m[..., 2 * s:, :] - m[..., : -2 * s, :]
    n = torch.cross(dv, du, dim=1)
    nn = n.norm(dim=1, keepdim=True)
    n = n / nn.clamp_min(1e-20)
    flip = (n * points).sum(1, keepdim=True) > 0
    n = torch.where(flip, -n, n)
    ok = valid & (cnt > 0.999) & (nn > 0)
    ok[..., :, :s] = False
    ok[..., :, -s:] = False
    ok[..., :s, :] = False
    ok[..., -s:, :] = False
    return n * ok, ok


# ------------------------------------------------------------------------------------ helpers
def plane_from_moments(n: Tensor, s1: Tensor, s2: Tensor, eiv: bool = False):
    """Plane fits from counts ``(R,)``, sums ``(R,3)`` and raw second moments ``(R,3,3)``
    (float64). Returns normal ``(R,3)`` towards the camera, ``d (R,)``, centroid, eigenvalues.

    ``eiv``: errors-in-variables normals for depth noise, which moves every point along its ray
    (nearly the same ray, the centroid's ``mu``, for a compact segment): the noise scatter is then
    rank one, ``S ~ mu mu^T``, and the ``n`` minimising ``n^T C n / n^T S n`` (see
    :func:`.describe._planes_from_cov`) is ``n ~ C^-1 mu``, exact for a noisy plane (``C n* =
    sigma^2 mu (mu . n*)`` when the true scatter has ``n*`` in its null space) and independent of
    the noise level. PCA tilts the plane of a strip only a few noise widths wide (a shelf front, a
    table leg at 2-3 m of Kinect) towards its narrow direction, by up to 90 deg. The first
    eigenvalue is then replaced by the residual variance ``n^T C n`` about that plane."""
    if n.device.type == "cpu" and not (n.requires_grad or s1.requires_grad or s2.requires_grad):
        from . import fits_jit

        if fits_jit.available():  # the same fits compiled (closed-form eigen solution of cells.sym3_eig)
            f = lambda t: np.ascontiguousarray(t.numpy(), np.float64)  # noqa: E731
            return tuple(torch.from_numpy(a) for a in fits_jit._planes_fit_kernel(f(n), f(s1), f(s2), bool(eiv)))
    mu = s1 / n.clamp_min(1e-12)[:, None]
    C = s2 / n.clamp_min(1e-12)[:, None, None] - mu[:, :, None] * mu[:, None, :]
    C = 0.5 * (C + C.transpose(-1, -2)) + 1e-18 * torch.eye(3, dtype=C.dtype, device=C.device)
    lam, vec = torch.linalg.eigh(C)
    nrm = vec[..., 0]
    if eiv:
        tr = torch.diagonal(C, dim1=-2, dim2=-1).sum(-1)
        x, info = torch.linalg.solve_ex(C + (1e-9 * tr)[:, None, None] * torch.eye(3, dtype=C.dtype, device=C.device), mu[..., None])
        x = x[..., 0]
        xn = torch.linalg.vector_norm(x, dim=-1)
        ok = (info == 0) & torch.isfinite(xn) & (xn > 0) & (n >= 3)
        nrm = torch.where(ok[:, None], x / torch.where(ok, xn, torch.ones_like(xn))[:, None], nrm)
        lam = torch.cat([torch.where(ok, torch.einsum("ri,rij,rj->r", nrm, C, nrm), lam[:, 0])[:, None], lam[:, 1:]], 1)
    nrm = torch.where(((nrm * mu).sum(-1, keepdim=True) > 0), -nrm, nrm)
    d = -(nrm * mu).sum(-1)
    return nrm, d, mu, lam.clamp_min(0)


def _shift(x: Tensor, dy: int, dx: int, fill) -> Tensor:
    """``out[i, j] = x[i + dy, j + dx]`` (``fill`` outside)."""
    H, W = x.shape[-2:]
    out = torch.full_like(x, fill)
    ys, yd = (slice(dy, H), slice(0, H - dy)) if dy >= 0 else (slice(0, H + dy), slice(-dy, H))
    xs, xd = (slice(dx, W), slice(0, W - dx)) if dx >= 0 else (slice(0, W + dx), slice(-dx, W))
    out[..., yd, xd] = x[..., ys, xs]
    return out


_N4 = ((0, 1), (0, -1), (1, 0), (-1, 0))
#: row / column steps of the reclamation's neighbour order (+x, -x, +y, -y)
_DR = np.array([0, 0, 1, -1])
_DC = np.array([1, -1, 0, 0])


@dataclass
class FrameSeg:
    """Result of the GRG stages for one frame (label image plus per-segment models).

    ``labels (H,W)`` long, ``-1`` none; models indexed by label: ``type (S,)`` (0 plane,
    1 cylinder, 5 other), ``n (S,3)`` plane normal or cylinder axis, ``d (S,)``, ``o (S,3)``
    cylinder origin, ``r (S,)`` radius (float64, detached); ``meta`` diagnostics.
    """

    labels: Tensor
    type: Tensor
    n: Tensor
    d: Tensor
    o: Tensor
    r: Tensor
    meta: dict


_MODEL_FIELDS = ("type", "n", "d", "o", "r", "m0", "m1", "m2", "s")
_MODEL_SHAPES = ((), (3,), (), (3,), (), (), (3,), (3, 3), ())


class _Models:
    """Per-frame table of segment models (float64) with moment sums for refits and merges.

    Fields (tensors, one row per segment): ``type (R,)`` int64, ``n (R,3)``, ``d (R,)``, ``o (R,3)``,
    ``r (R,)``, ``m0 (R,)``, ``m1 (R,3)``, ``m2 (R,3,3)``, ``s (R,)``. On the CPU, :meth:`add` keeps
    the new rows' values as Python numbers and appends them all at the next access of a field (one
    concatenation per field instead of nine per added row: the curved stage adds dozens)."""

    def __init__(self, dev):
        z = lambda *s: torch.zeros(*s, dtype=torch.float64, device=dev)  # noqa: E731
        self.dev = dev
        self._cpu = torch.device(dev).type == "cpu"
        self._t = {"type": torch.zeros(0, dtype=torch.long, device=dev), "n": z(0, 3), "d": z(0), "o": z(0, 3), "r": z(0),
                   "m0": z(0), "m1": z(0, 3), "m2": z(0, 3, 3),
                   "s": z(0)}  # s: RMS residual of the segment's own fit (m)
        self._pending = []  # rows added but not yet appended (lists of Python numbers per field)

    def _flush(self) -> None:
        rows, self._pending = self._pending, []
        for j, k in enumerate(_MODEL_FIELDS):
            t = self._t[k]
            new = torch.tensor([r[j] for r in rows], dtype=t.dtype, device=t.device).view(len(rows), *_MODEL_SHAPES[j])
            self._t[k] = torch.cat([t, new])

    def __len__(self):
        return int(self._t["type"].shape[0]) + len(self._pending)

    def extend(self, other: "_Models") -> int:
        """Append another table; returns the id offset of its entries."""
        off = len(self)
        for k in _MODEL_FIELDS:
            setattr(self, k, torch.cat([getattr(self, k), getattr(other, k)]))
        return off

    def add_rows(self, typ: int, n: Tensor, d: Tensor, o: Tensor, r: Tensor, m0: Tensor, m1: Tensor, m2: Tensor,
                 s: Tensor) -> Tensor:
        """Append ``M`` rows of one type at once (``n, o, m1 (M,3)``, ``d, r, m0, s (M,)``, ``m2
        (M,3,3)``, float64; the values as :meth:`add` stores them); returns their ids ``(M,)``."""
        off = len(self)
        vals = (n, d, o, r, m0, m1, m2, s)
        M = int(n.shape[0])
        for k, v, sh in zip(_MODEL_FIELDS, (torch.full((M,), int(typ), dtype=torch.long, device=self.dev),) + vals,
                            _MODEL_SHAPES):
            t = getattr(self, k)  # (flushes rows added one by one before)
            self._t[k] = torch.cat([t, v.to(t.dtype).reshape(M, *sh)])
        return torch.arange(off, off + M, device=self.dev)

    def rows(self, idx: Tensor, device=None) -> "_Models":
        """A new table of the rows ``idx`` (in that order), on ``device`` (default: this table's)."""
        dev = self.dev if device is None else device
        out = _Models(dev)
        for k in _MODEL_FIELDS:
            out._t[k] = getattr(self, k)[idx].to(dev)
        return out

    def add(self, typ, n, d, o, r, m0, m1, m2, s=None) -> int:
        vals = (n, d, o, r, m0, m1, m2, 0.0 if s is None else s)
        if self._cpu and not any(isinstance(v, Tensor) and v.requires_grad for v in vals):
            # the values now (later changes of the arguments do not reach the table) as Python
            # numbers (exact: float32 values are doubles too), appended later (_flush gives the
            # rows their shapes); ``tolist`` per value costs a tenth of a torch concatenation
            row = [int(typ)]
            for v, sh in zip(vals, _MODEL_SHAPES[1:]):
                x = v.tolist() if isinstance(v, (Tensor, np.ndarray)) else float(v)
                if sh == ():
                    row.append(float(x if not isinstance(x, list) else x[0]))
                elif len(sh) == 1:
                    row.append([float(a) for a in x])
                else:
                    row.append([float(a) for q in x for a in (q if isinstance(q, list) else [q])])
            self._pending.append(row)
            return len(self) - 1
        if self._pending:
            self._flush()
        s = torch.zeros((), dtype=torch.float64, device=self.dev) if s is None else s
        vals = vals[:-1] + (s,)
        t = self._t
        t["type"] = torch.cat([t["type"], torch.tensor([typ], dtype=torch.long, device=self.dev)])
        for k, v, sh in zip(_MODEL_FIELDS[1:], vals, _MODEL_SHAPES[1:]):
            t[k] = torch.cat([t[k], torch.as_tensor(v, dtype=torch.float64, device=self.dev).reshape(1, *sh)])
        return len(self) - 1


def _model_field(k: str):
    def get(self):
        if self._pending:
            self._flush()
        return self._t[k]

    def put(self, v):
        if self._pending:
            self._flush()
        self._t[k] = v

    return property(get, put, doc=f"the ``{k}`` column of the table")


for _k in _MODEL_FIELDS:
    setattr(_Models, _k, _model_field(_k))
del _k


def _cell_moments(st, b: int):
    """Raw moments of every cell of frame ``b``: n ``(Hc,Wc)``, s1 ``(Hc,Wc,3)``, s2 ``(Hc,Wc,3,3)``
    (zero where not ``ok``; from ``st.raw`` when the compiled pass gave them: the same values)."""
    if st.raw is not None:
        return tuple(x[b] for x in st.raw)
    n = st.n[b] * st.ok[b]
    s1 = st.mu[b] * n[..., None]
    s2 = (st.cov[b] + st.mu[b][..., :, None] * st.mu[b][..., None, :]) * n[..., None, None]
    return n, s1, s2


def _region_fit(Lc: Tensor, n: Tensor, s1: Tensor, s2: Tensor, R: int):
    """Summed moments and plane fits of cell regions ``Lc (Hc,Wc)`` in [-1, R)."""
    dev = Lc.device
    if dev.type == "cpu":
        from . import rings as _rk

        if _rk.available():  # the same sums in one compiled pass (block order, as index_add_)
            a, b, c = _rk._region_moments_kernel(Lc.reshape(-1).numpy(), n.reshape(-1).numpy(), s1.reshape(-1, 3).numpy(),
                                                 s2.reshape(-1, 9).numpy(), int(R))
            m0, m1, m2 = torch.from_numpy(a), torch.from_numpy(b), torch.from_numpy(c).view(R, 3, 3)
            nrm, d, mu, lam = plane_from_moments(m0, m1, m2)
            return m0, m1, m2, nrm, d, mu, lam
    sel = Lc >= 0
    lab = Lc[sel]
    m0 = torch.zeros(R, dtype=torch.float64, device=dev).index_add_(0, lab, n[sel])
    m1 = torch.zeros(R, 3, dtype=torch.float64, device=dev).index_add_(0, lab, s1[sel])
    m2 = torch.zeros(R, 9, dtype=torch.float64, device=dev).index_add_(0, lab, s2[sel].reshape(-1, 9)).view(R, 3, 3)
    nrm, d, mu, lam = plane_from_moments(m0, m1, m2)
    return m0, m1, m2, nrm, d, mu, lam


# ------------------------------------------------------------------------------ cell stages
def _grow_cells(Lc, planar, cn, cmu, cnrm, sig_c, ms, prm: GRGParams, cos_g: Tensor | None = None):
    """Parallel ring-by-ring growing of cell regions (step 3 of the module doc). The 4 neighbour
    directions are handled as one stacked tensor; work is restricted to the free planar blocks.
    ``cos_g (Hc,Wc)``: per-block cosine of the largest normal angle to the segment plane (the
    block's own normal uncertainty, at most ``alpha_th``); without it ``cos(alpha_th)``."""
    R = int(Lc.max()) + 1
    cos_a = math.cos(prm.alpha_th)
    n, s1, s2 = ms
    Hc, Wc = Lc.shape
    fidx = torch.nonzero((planar & (Lc < 0)).view(-1)).squeeze(1)  # candidate blocks (flat)
    if fidx.numel() == 0:
        return Lc
    rr, cc = fidx // Wc, fidx % Wc
    nb = torch.stack([fidx + 1, fidx - 1, fidx + Wc, fidx - Wc], 1)
    inb = torch.stack([cc < Wc - 1, cc > 0, rr < Hc - 1, rr > 0], 1)
    nb = nb.clamp(0, Hc * Wc - 1)
    mu_f, n_f, tol_f = cmu.reshape(-1, 3)[fidx], cnrm.reshape(-1, 3)[fidx], prm.k_px * sig_c.reshape(-1)[fidx]
    ca_f = torch.full_like(tol_f, cos_a) if cos_g is None else cos_g.reshape(-1)[fidx]
    Lf = Lc.reshape(-1).clone()
    if Lc.device.type == "cpu" and cos_g is None:
        from . import rings as _rk

        if _rk.available():  # the same rings compiled, between the refits
            args = [a.contiguous().numpy() for a in (fidx, nb, inb, mu_f, n_f, tol_f, ca_f)]
            Ln = Lf.numpy()
            for it in range(0, prm.cell_iters, 3):
                _, _, _, pn, pd, _, _ = _region_fit(Lf.view(Hc, Wc), n, s1, s2, R)
                alive, stop = _rk._grow_rings_kernel(Ln, *args, pn.numpy(), pd.numpy(), min(3, prm.cell_iters - it))
                if stop:
                    break
                args = [a[alive] for a in args]
            return Lf.view(Hc, Wc)
    for it in range(prm.cell_iters):
        if it % 3 == 0:  # running mean: refit the segment planes every few rings
            _, _, _, pn, pd, _, _ = _region_fit(Lf.view(Hc, Wc), n, s1, s2, R)
        ln = torch.where(inb, Lf[nb], torch.full_like(nb, -1))  # (F,4)
        l0 = ln.clamp_min(0)
        pl = pn[l0]  # (F,4,3)
        res = (pl[..., 0] * mu_f[:, None, 0] + pl[..., 1] * mu_f[:, None, 1] + pl[..., 2] * mu_f[:, None, 2] + pd[l0]).abs()
        cosang = pl[..., 0] * n_f[:, None, 0] + pl[..., 1] * n_f[:, None, 1] + pl[..., 2] * n_f[:, None, 2]
        ok = (ln >= 0) & (res <= tol_f[:, None]) & (cosang > ca_f[:, None])
        res = torch.where(ok, res, torch.full_like(res, float("inf")))
        best, k = res.min(1)
        got = torch.isfinite(best)
        ng = int(got.sum())
        if ng == 0:
            break
        Lf[fidx[got]] = torch.gather(ln, 1, k[:, None])[:, 0][got]
        keep = ~got
        fidx, nb, inb, mu_f, n_f, tol_f, ca_f = fidx[keep], nb[keep], inb[keep], mu_f[keep], n_f[keep], tol_f[keep], ca_f[keep]
        if ng < 3 or fidx.numel() == 0:  # the rest is border work for the pixel stage
            break
    return Lf.view(Hc, Wc)


# --------------------------------------------------------------------------- pixel borders
def _pixel_borders(Lc: Tensor, models: _Models, Pp: Tensor, Vp: Tensor, sig_pad: Tensor, c: int, prm: GRGParams) -> Tensor:
    """Pixel labels ``(Hp,Wp)`` from block labels ``Lc (Hc,Wc)``, with per-pixel decisions in the
    border blocks only (gathered by index, no full-image block copies).

    ``Pp (3,Hp,Wp)`` points, ``Vp (Hp,Wp)`` validity, ``sig_pad (Hp,Wp)`` noise bound.
    """
    Hc, Wc = Lc.shape
    if Lc.device.type == "cpu" and len(models):
        from . import rings as _rk

        if _rk.available():  # the same decisions in one compiled pass over the blocks
            return _rk.pixel_borders_numba(Lc, models, Pp, Vp, sig_pad, c, prm.k_px)
    Wp = Wc * c
    offs = [(0, 0), (0, 1), (0, -1), (1, 0), (-1, 0)]
    nb = torch.stack([_shift(Lc, dy, dx, -1) for dy, dx in offs], -1)  # (Hc,Wc,5)
    border = (nb != Lc[..., None]).any(-1) & (nb >= 0).any(-1)
    K_ = nb.shape[-1]
    Lp = Lc[:, None, :, None].expand(Hc, c, Wc, c).reshape(Hc * c, Wp).masked_fill(~Vp, -1)
    idx = flat_nonzero(border)
    if idx.numel() == 0 or len(models) == 0:
        return Lp
    cand = nb.view(-1, K_)[idx]  # (Nb,5)
    # distinct candidates only (a border block mostly sees 2-3 segments): duplicates -> -1, sorted
    # to the end, columns beyond the largest distinct count dropped
    cand, _ = cand.sort(1, descending=True)
    dup = torch.zeros_like(cand, dtype=torch.bool)
    dup[:, 1:] = cand[:, 1:] == cand[:, :-1]
    cand = torch.where(dup, torch.full_like(cand, -1), cand)
    cand, _ = cand.sort(1, descending=True)
    k_eff = max(1, int((cand >= 0).sum(1).max()))
    cand = cand[:, :k_eff].contiguous()
    dy = torch.arange(c, device=Lc.device).repeat_interleave(c)
    dx = torch.arange(c, device=Lc.device).repeat(c)
    pix = ((idx // Wc)[:, None] * c + dy[None]) * Wp + (idx % Wc)[:, None] * c + dx[None]  # (Nb,cc)
    Pf = Pp.reshape(3, -1)
    p = Pf.index_select(1, pix.view(-1)).view(3, *pix.shape).transpose(0, 1)  # (Nb,3,cc)
    Vsel = Vp.reshape(-1)[pix]
    dt = p.dtype
    c0 = cand.clamp_min(0)
    typ = models.type[c0]
    nn = models.n.to(dt)[c0]  # (Nb,9,3)
    x, y, z = p[:, None, 0], p[:, None, 1], p[:, None, 2]
    ndot = nn[..., 0:1] * x + nn[..., 1:2] * y + nn[..., 2:3] * z
    rp = (ndot + models.d.to(dt)[c0][..., None]).abs()
    cos_i = (ndot.abs() / (x * x + y * y + z * z).sqrt().clamp_min(1e-12)).clamp_min(0.2)
    res = rp
    if bool((typ == CYL).any()):
        o = models.o.to(dt)[c0]
        qx, qy, qz = x - o[..., 0:1], y - o[..., 1:2], z - o[..., 2:3]
        al = nn[..., 0:1] * qx + nn[..., 1:2] * qy + nn[..., 2:3] * qz
        rx, ry, rz = qx - al * nn[..., 0:1], qy - al * nn[..., 1:2], qz - al * nn[..., 2:3]
        rc = ((rx * rx + ry * ry + rz * rz).sqrt() - models.r.to(dt)[c0][..., None]).abs()
        res = torch.where((typ == CYL)[..., None], rc, rp)
    sgi = sig_pad.reshape(-1)[pix][:, None, :]
    sgi = torch.where((typ == PLANE)[..., None], sgi * cos_i, sgi)
    tol = prm.k_px * torch.maximum(sgi, models.s.to(dt)[c0][..., None])
    bad = (cand < 0)[..., None] | (typ == OTHER)[..., None] | (res > tol)
    res = torch.where(bad, torch.full_like(res, float("inf")), res)
    best, arg = res.min(1)
    lab = torch.gather(cand, 1, arg)
    lab = torch.where(torch.isfinite(best) & Vsel, lab, torch.full_like(lab, -1))
    Lp.view(-1)[pix.reshape(-1)] = lab.reshape(-1)
    return Lp


def _model_residual(models: _Models, lab: Tensor, p: Tensor) -> Tensor:
    """Distance of points ``p (N,3)`` to the models ``lab (N,)`` (inf for "other")."""
    t = models.type[lab]
    nx, ny, nz = models.n[:, 0][lab], models.n[:, 1][lab], models.n[:, 2][lab]
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    rp = (nx * x + ny * y + nz * z + models.d[lab]).abs()
    out = rp
    if bool((models.type == CYL).any()):
        qx, qy, qz = x - models.o[:, 0][lab], y - models.o[:, 1][lab], z - models.o[:, 2][lab]
        a = nx * qx + ny * qy + nz * qz
        wx, wy, wz = qx - a * nx, qy - a * ny, qz - a * nz
        rc = ((wx * wx + wy * wy + wz * wz).sqrt() - models.r[lab]).abs()
        out = torch.where(t == CYL, rc, rp)
    return torch.where(t == OTHER, torch.full_like(out, float("inf")), out)


def _fill(L: Tensor, P: Tensor, V: Tensor, models: _Models, sig: Tensor, jump: Tensor, prm: GRGParams) -> Tensor:
    """Final border fill: free valid pixels join a depth-continuous 4-neighbour segment whose model
    they fit within ``k_fill * k_px`` noise units (smallest residual wins), ``fill_iters`` rings.
    On the CPU the same rings run compiled (:func:`.rings.fill_numba`) when numba is available."""
    if len(models) == 0 or prm.fill_iters <= 0:
        return L
    if L.device.type == "cpu":
        from . import rings as _rk

        if _rk.available():  # the same rings, compiled (segmentation/rings.py)
            return _rk.fill_numba(L, P, V, models, sig, jump, prm)
    H, W = L.shape
    Lf = L.reshape(-1).clone()
    Pf = P.reshape(3, -1)
    zf = Pf[2]
    cand = flat_nonzero(V.reshape(-1) & (Lf < 0))
    for _ in range(prm.fill_iters):
        if cand.numel() == 0:
            break
        r, c = cand // W, cand % W
        nb = torch.stack([cand - 1, cand + 1, cand - W, cand + W], 1)
        inb = torch.stack([c > 0, c < W - 1, r > 0, r < H - 1], 1)
        nb = nb.clamp(0, H * W - 1)
        ln = Lf[nb]
        use = inb & (ln >= 0) & ((zf[nb] - zf[cand, None]).abs() <= jump.reshape(-1)[cand, None])
        front = use.any(1)
        if not bool(front.any()):
            break
        ci, ln, use = cand[front], ln[front], use[front]
        p = Pf[:, ci].T.to(torch.float64)
        best_r = torch.full((ci.shape[0],), float("inf"), dtype=torch.float64, device=L.device)
        best_l = torch.full((ci.shape[0],), -1, dtype=torch.long, device=L.device)
        tol0 = sig.reshape(-1)[ci].to(torch.float64)
        p_norm = torch.linalg.vector_norm(p, dim=-1).clamp_min(1e-12)  # = cos_incidence's, once for the 4 directions
        for k in range(4):
            lk = ln[:, k].clamp_min(0)
            res = _model_residual(models, lk, p)
            cos_k = ((models.n[lk] * p).sum(-1).abs() / p_norm).clamp_min(0.2)
            ci_ = torch.where(models.type[lk] == PLANE, cos_k, torch.ones_like(tol0))
            tol = prm.k_fill * prm.k_px * torch.maximum(tol0 * ci_, models.s[lk])
            ok = use[:, k] & (res <= tol) & (res < best_r)
            best_r = torch.where(ok, res, best_r)
            best_l = torch.where(ok, lk, best_l)
        got = best_l >= 0
        if not bool(got.any()):
            break
        gi = ci[got]
        Lf[gi] = best_l[got]
        # next ring: only free pixels next to the ones just labelled (the models do not change, so
        # every other free pixel would decide as in this ring)
        nxt = torch.cat([gi - 1, gi + 1, gi - W, gi + W]).clamp(0, H * W - 1)
        nxt = nxt[(Lf[nxt] < 0) & V.reshape(-1)[nxt]]
        cand = torch.unique(nxt)
    return Lf.view(H, W)


def _reclaim_front(Lf: Tensor, H: int, W: int, tk: Tensor, mv: Tensor, R: int, Vf: Tensor) -> Tensor:
    """Front of the reclamation: of every 4-neighbour pair with different labels, the movable side
    when the other side is a taking plane (two full-image comparisons, the rest on the pairs)."""
    L2 = Lf.view(H, W)
    ih = flat_nonzero(L2[:, 1:] != L2[:, :-1])
    iv = flat_nonzero(L2[1:, :] != L2[:-1, :])
    a = torch.cat([(ih // (W - 1)) * W + ih % (W - 1), iv])
    b = torch.cat([a[: ih.numel()] + 1, iv + W])
    la = torch.where(Lf[a] >= 0, Lf[a], torch.full_like(a, R))
    lb = torch.where(Lf[b] >= 0, Lf[b], torch.full_like(b, R))
    mk = torch.zeros(H * W, dtype=torch.bool, device=Lf.device)  # sorted unique pixels (a mask: cheaper than torch.unique)
    mk[a[tk[lb] & mv[la]]] = True
    mk[b[tk[la] & mv[lb]]] = True
    cand = flat_nonzero(mk)
    return cand[Vf[cand]]


class _SubMoments:
    """Moment sums of the segments' pixels on every ``sub``-th row and column (float64, scaled by
    ``sub^2``), kept up to date under label changes; refits the plane models from them (a plane
    fit needs no more than a regular subsample)."""

    def __init__(self, L: Tensor, P: Tensor, R: int, sub: int = 2):
        H, W = L.shape
        self.sub, self.W, self.R, self.P = sub, W, R, P.reshape(3, -1)
        Ps = P[:, ::sub, ::sub].reshape(3, -1)
        self.Ps = Ps  # the subsampled points (shared with the carving)
        from .classify import _bin_moments
        from . import rings as _rk

        if L.device.type == "cpu" and _rk.available():  # one compiled pass, no gathers
            m0, m1, m2 = _rk.sub_moments_numba(L, P, sub, R)
        else:
            Ls = L[::sub, ::sub].reshape(-1)
            sel = flat_nonzero(Ls >= 0)
            m0, m1, m2 = _bin_moments(Ls[sel], Ps[:, sel].to(torch.float64), R)
        f = float(sub * sub)
        self.m0, self.m1, self.m2 = m0 * f, m1 * f, m2 * f

    def move(self, idx: Tensor, old: Tensor, new: Tensor) -> None:
        """Pixels ``idx`` (flat) changed their label from ``old`` to ``new`` (``-1`` = none)."""
        from . import rings as _rk

        if idx.device.type == "cpu" and _rk.available() and self.m2.is_contiguous() and self.m1.is_contiguous():
            # the same sums in one compiled pass, in place (same order: departures, then arrivals)
            _rk._sub_move_kernel(idx.contiguous().numpy(), old.contiguous().numpy(), new.contiguous().numpy(), self.P.numpy(),
                                 int(self.W), int(self.sub), float(self.sub * self.sub), self.m0.numpy(), self.m1.numpy(),
                                 self.m2.view(-1, 9).numpy())
            return
        on = ((idx // self.W) % self.sub == 0) & ((idx % self.W) % self.sub == 0)
        if not bool(on.any()):
            return
        idx, old, new = idx[on], old[on], new[on]
        p = self.P[:, idx].T.to(torch.float64)
        f = float(self.sub * self.sub)
        pp = (p[:, :, None] * p[:, None, :]).reshape(-1, 9)
        for lab, sgn in ((old, -f), (new, f)):
            k = lab >= 0
            if bool(k.any()):
                self.m0.index_add_(0, lab[k], torch.full((int(k.sum()),), sgn, dtype=torch.float64, device=p.device))
                self.m1.index_add_(0, lab[k], sgn * p[k])
                self.m2.view(-1, 9).index_add_(0, lab[k], sgn * pp[k])

    def refit(self, models: _Models) -> None:
        """Plane models (moment sums, ``n``, ``d``, centroid, RMS) from the sums, in place; segments
        with fewer than 3 samples and non-plane models keep theirs."""
        u = (models.type == PLANE) & (self.m0 >= 3 * self.sub * self.sub)
        if not bool(u.any()):
            return
        nrm, d, mu, lam = plane_from_moments(self.m0, self.m1, self.m2)
        models.m0 = torch.where(u, self.m0, models.m0)
        models.m1 = torch.where(u[:, None], self.m1, models.m1)
        models.m2 = torch.where(u[:, None, None], self.m2, models.m2)
        models.n = torch.where(u[:, None], nrm, models.n)
        models.d = torch.where(u, d, models.d)
        models.o = torch.where(u[:, None], mu, models.o)
        models.s = torch.where(u, lam[:, 0].sqrt(), models.s)


def _cross_np(x, y):
    """Row-wise cross product of ``(K,3)`` arrays (np.cross's axis handling costs more than the
    arithmetic on the small arrays of a ring)."""
    x0, x1, x2 = x[:, 0], x[:, 1], x[:, 2]
    y0, y1, y2 = y[:, 0], y[:, 1], y[:, 2]
    return np.stack([x1 * y2 - x2 * y1, x2 * y0 - x0 * y2, x0 * y1 - x1 * y0], 1)


def _crease_side(xp, cross, a, b, mn, md, p, pa, pb):
    """For pixels ``p (K,3)`` that fit both plane ``a (K,)`` (their own) and plane ``b (K,)`` (a
    neighbour's offer): the plane through the camera centre and the two planes' intersection line
    cuts the image at the crease; ``pa``/``pb (K,3)`` are points of ``a`` and ``b`` one probe further
    inside each segment. Returns ``(decided, take_b)``: decided where the two probes lie on opposite
    sides of that plane, and then ``take_b`` where ``p`` lies on ``b``'s side."""
    na, nb = mn[a], mn[b]
    u = cross(na, nb)
    c = (na * nb).sum(1)
    det = 1.0 - c * c
    ok = det > 1e-12
    det = xp.where(ok, det, xp.ones_like(det))
    ha, hb = -md[a], -md[b]
    x0 = ((ha - hb * c) / det)[:, None] * na + ((hb - ha * c) / det)[:, None] * nb  # a point of the line
    m = cross(x0, u)
    sp, sa, sb = (m * p).sum(1), (m * pa).sum(1), (m * pb).sum(1)
    return ok & (sa * sb < 0), sp * sb > 0


def _rings_torch(Lf, cand, Pf, Vf, sig, jump, fixed, tk, mn, md, ms, kp, iters, H, W, R, log, probe=0):
    """The rings of :func:`_reclaim` (torch, any device): ``Lf`` is updated in place; returns the
    number of label changes, appends ``(pixels, old, new)`` to ``log`` when it is a list."""
    dev = Lf.device
    N = H * W
    n_ch = 0
    for _ in range(iters):
        own = Lf[cand]
        movable = (own < 0) | ~fixed[own.clamp_min(0)]
        cand, own = cand[movable], own[movable]
        if cand.numel() == 0:
            break
        p = Pf[:, cand].T  # (N,3)
        inv_r = (p * p).sum(1).clamp_min(1e-24).rsqrt()
        s0 = kp * sig[cand]
        z0 = p[:, 2]
        j0 = jump[cand]

        def score(lab, k):
            """residual / tolerance of the points ``k`` to the taking planes ``lab``"""
            dot = (mn[lab] * p[k]).sum(1)
            r = (dot + md[lab]).abs()
            return r / torch.maximum(s0[k] * (dot.abs() * inv_r[k]).clamp_min(0.2), ms[lab])

        best = torch.full((cand.numel(),), float("inf"), dtype=p.dtype, device=dev)
        ko = torch.nonzero(tk[torch.where(own >= 0, own, torch.full_like(own, R))]).squeeze(1)
        best[ko] = score(own[ko], ko)
        # the 4 neighbours at once (N,4); only the pairs that can change a label are scored
        rr, cc = cand // W, cand % W
        nb = torch.stack([cand + 1, cand - 1, cand + W, cand - W], 1).clamp(0, N - 1)
        inb = torch.stack([cc < W - 1, cc > 0, rr < H - 1, rr > 0], 1)
        ln = Lf[nb]
        use = inb & (ln != own[:, None]) & (ln >= 0) & ((Pf[2][nb] - z0[:, None]).abs() <= j0[:, None])
        use &= tk[torch.where(use, ln, torch.full_like(ln, R))]
        kk = flat_nonzero(use)
        sc4 = torch.full(use.shape, float("inf"), dtype=p.dtype, device=dev)
        if kk.numel():
            sc4.view(-1)[kk] = score(ln.view(-1)[kk], kk // 4)
        bs, bj = sc4.min(1)
        better = (bs <= 1.0) & (bs < best)
        amb = torch.nonzero((bs <= 1.0) & (best <= 1.0)).squeeze(1) if probe > 0 else bj[:0]
        if amb.numel():  # both planes fit: the side of the crease decides (see _crease_side)
            a_, k_ = own[amb], bj[amb]
            b_ = ln[amb, k_]
            dr = torch.as_tensor(_DR, device=dev)[k_]
            dc = torch.as_tensor(_DC, device=dev)[k_]
            ra, ca = rr[amb] - probe * dr, cc[amb] - probe * dc
            rb, cb = rr[amb] + (probe + 1) * dr, cc[amb] + (probe + 1) * dc
            ia, ib = (ra * W + ca).clamp(0, N - 1), (rb * W + cb).clamp(0, N - 1)
            inside = (ra >= 0) & (ra < H) & (ca >= 0) & (ca < W) & (rb >= 0) & (rb < H) & (cb >= 0) & (cb < W)
            inside &= (Lf[ia] == a_) & (Lf[ib] == b_)
            dec, tb = _crease_side(torch, lambda x, y: torch.linalg.cross(x, y, dim=-1), a_, b_, mn, md, p[amb], Pf[:, ia].T, Pf[:, ib].T)
            dec &= inside
            better[amb[dec]] = tb[dec]
        best_l = torch.where(better, torch.gather(ln, 1, bj[:, None])[:, 0], own)
        ch = best_l != own
        if not bool(ch.any()):
            break
        cc_, new = cand[ch], best_l[ch]
        if log is not None:
            log.append((cc_, own[ch], new))
        Lf[cc_] = new
        n_ch += int(cc_.numel())
        # next front: the changed pixels' 4-neighbours of another label (a neighbour that now
        # shares the changed pixel's label got no new offer from it)
        nxt = torch.cat([cc_ + 1, cc_ - 1, cc_ + W, cc_ - W]).clamp(0, N - 1)
        nxt = nxt[(Lf[nxt] != new.repeat(4)) & Vf[nxt]]
        cand = torch.unique(nxt)
    return n_ch


def _rings_np(Lf, cand, Pf, Vf, sig, jump, fixed, tk, mn, md, ms, kp, iters, H, W, R, log, probe=0):
    """:func:`_rings_torch` in NumPy on CPU tensors (the same operations; after the first ring
    the fronts hold a few hundred pixels, where torch's per-operation overhead dominates)."""
    L_ = Lf.numpy()  # shares memory: updated in place
    cand = cand.numpy()
    P_, V_, sg, jp = Pf.numpy(), Vf.numpy(), sig.numpy(), jump.numpy()
    fx, tk_, mn_, md_, ms_ = fixed.numpy(), tk.numpy(), mn.numpy(), md.numpy(), ms.numpy()
    z_ = P_[2]
    N = H * W
    n_ch = 0
    for _ in range(iters):
        own = L_[cand]
        movable = (own < 0) | ~fx[np.maximum(own, 0)]
        cand, own = cand[movable], own[movable]
        if cand.size == 0:
            break
        p = P_[:, cand].T
        inv_r = 1.0 / np.sqrt(np.maximum((p * p).sum(1), 1e-24))
        s0 = kp * sg[cand]
        j0 = jp[cand]

        def score(lab, k):
            dot = (mn_[lab] * p[k]).sum(1)
            r = np.abs(dot + md_[lab])
            return r / np.maximum(s0[k] * np.maximum(np.abs(dot) * inv_r[k], 0.2), ms_[lab])

        best = np.full(cand.size, np.inf, dtype=p.dtype)
        ko = np.flatnonzero(tk_[np.where(own >= 0, own, R)])
        best[ko] = score(own[ko], ko)
        rr, cc = np.divmod(cand, W)
        nb = np.clip(np.stack([cand + 1, cand - 1, cand + W, cand - W], 1), 0, N - 1)
        inb = np.stack([cc < W - 1, cc > 0, rr < H - 1, rr > 0], 1)
        ln = L_[nb]
        use = inb & (ln != own[:, None]) & (ln >= 0) & (np.abs(z_[nb] - p[:, 2:3]) <= j0[:, None])
        use &= tk_[np.where(use, ln, R)]
        kk = np.flatnonzero(use)
        sc4 = np.full(use.shape, np.inf, dtype=p.dtype)
        if kk.size:
            sc4.reshape(-1)[kk] = score(ln.reshape(-1)[kk], kk // 4)
        bj = sc4.argmin(1)
        bs = sc4[np.arange(cand.size), bj]
        better = (bs <= 1.0) & (bs < best)
        amb = np.flatnonzero((bs <= 1.0) & (best <= 1.0)) if probe > 0 else np.zeros(0, np.int64)
        if amb.size:  # both planes fit: the side of the crease decides (see _crease_side)
            a_, k_ = own[amb], bj[amb]
            b_ = ln[amb, k_]
            dr, dc = _DR[k_], _DC[k_]
            ra, ca = rr[amb] - probe * dr, cc[amb] - probe * dc
            rb, cb = rr[amb] + (probe + 1) * dr, cc[amb] + (probe + 1) * dc
            ia, ib = np.clip(ra * W + ca, 0, N - 1), np.clip(rb * W + cb, 0, N - 1)
            inside = (ra >= 0) & (ra < H) & (ca >= 0) & (ca < W) & (rb >= 0) & (rb < H) & (cb >= 0) & (cb < W)
            inside &= (L_[ia] == a_) & (L_[ib] == b_)
            dec, tb = _crease_side(np, _cross_np, a_, b_, mn_, md_, p[amb], P_[:, ia].T, P_[:, ib].T)
            dec &= inside
            better[amb[dec]] = tb[dec]
        best_l = np.where(better, ln[np.arange(cand.size), bj], own)
        ch = best_l != own
        if not ch.any():
            break
        cc_, new = cand[ch], best_l[ch]
        if log is not None:
            log.append((torch.from_numpy(cc_), torch.from_numpy(own[ch]), torch.from_numpy(new)))
        L_[cc_] = new
        n_ch += int(cc_.size)
        nxt = np.clip(np.concatenate([cc_ + 1, cc_ - 1, cc_ + W, cc_ - W]), 0, N - 1)
        nxt = nxt[(L_[nxt] != np.tile(new, 4)) & V_[nxt]]
        cand = np.unique(nxt)
    return n_ch


#: convergence tolerance of the reclamation's refit rounds: the largest share of its pixels any
#: plane segment gained or lost in a round, below which no further refit round runs
_REFIT_TOL = 0.02


def _moved_share(log, cnt: Tensor, take: Tensor) -> float:
    """Largest ``(pixels gained + lost) / size`` over the taking segments of the first ``len(cnt)``
    labels, from a round's ``log`` of ``(pixels, old labels, new labels)``."""
    if not log:
        return 0.0
    R0 = int(cnt.numel())
    lab = torch.cat([x for _, old, new in log for x in (old, new)]).cpu().numpy()
    lab = np.where((lab >= 0) & (lab < R0), lab, R0)
    mv = torch.from_numpy(np.bincount(lab, minlength=R0 + 1).astype(np.float64))
    tk0 = take[:R0].cpu()
    if not bool(tk0.any()):
        return 0.0
    return float((mv[:R0][tk0] / cnt.cpu()[tk0].to(torch.float64).clamp_min(1.0)).max())


def _reclaim(L: Tensor, P: Tensor, V: Tensor, models: _Models, sig: Tensor, jump: Tensor, prm: GRGParams,
             iters: int = 8, refits: int = 2, carve=None, probe: int = 0) -> Tensor:
    """Boundary reclamation: iterative label propagation restricted by the point-to-plane distance.

    Ring by ring, every pixel next to a plane segment other than its own (free, of an "other" or a
    too small segment, or of another plane) takes the depth-continuous 4-neighbour plane that it
    fits best in noise units, ``|n.p + d| / (k_px max(sigma cos, rms)) <= 1``, when that beats its
    own plane. Border bands left unlabelled or given to a neighbour go back to the face they lie on;
    cylinder pixels stay. Only the pixels next to last ring's changes are revisited (a front).
    Then, ``refits`` times, the planes are refitted from their pixels (the faces as reclaimed: a
    plane that held a band of a neighbouring face moves back onto its own face, and its RMS, which
    bounds its tolerance, drops) and the rings run again from all borders; the models are left
    refitted (the final merge judges the segments as they are). ``iters`` rings per round.
    ``carve = (noise, fx, cell)``: after the first refit, faces hidden in a segment (see
    :func:`_carve`) become plane segments of their own, which take pixels from then on.
    ``probe > 0``: a pixel that fits both its own plane and the offered one (a crease band, where
    the point-to-plane distance cannot tell) follows the side of the crease (:func:`_crease_side`),
    judged from the pixels ``probe`` steps inside each segment along the offer's direction (when
    both are still of their segment and lie on opposite sides); otherwise the scores decide.
    ``L (H,W)`` labels, ``P (3,H,W)``, ``V (H,W)``, ``sig``/``jump (H,W)``. Returns new labels."""
    R = len(models)
    if R == 0 or iters <= 0:
        return L
    H, W = L.shape
    dev = L.device
    Lf = L.reshape(-1).clone()
    Pf = P.reshape(3, -1)
    Vf = V.reshape(-1)
    Ls = L[::2, ::2]  # sizes from a subsample (enough for the size tests)
    if Ls.device.type == "cpu":
        cnt = torch.from_numpy(np.bincount(Ls.numpy().reshape(-1) + 1, minlength=R + 1)[1:] * 4)
    else:
        cnt = torch.bincount(Ls.reshape(-1) + 1, minlength=R + 1)[1:] * 4
    take = (models.type == PLANE) & (cnt >= prm.s_min_plane)
    if not bool(take.any()):
        return L
    fixed = (models.type == CYL) | ((models.type == PLANE) & ~take & (cnt >= prm.s_min))
    dt = P.dtype
    tk = torch.cat([take, torch.zeros(1, dtype=torch.bool, device=dev)])  # index R = none
    mv = torch.cat([~fixed, torch.ones(1, dtype=torch.bool, device=dev)])  # movable pixels' labels
    rings, front = _rings_torch, _reclaim_front
    if dev.type == "cpu":
        from . import rings as _rk

        rings, front = (_rk.rings_numba, _rk.front_numba) if _rk.available() else (_rings_np, _reclaim_front)
    sg, jp = sig.reshape(-1).contiguous(), jump.reshape(-1).to(dt).contiguous()
    mom, log = None, None
    converged = False  # the last rings moved no plane segment by more than _REFIT_TOL of its pixels
    for rnd in range(refits + 1):
        if rnd:  # refit the planes from their pixels (the faces as reclaimed)
            if mom is None:
                mom = _SubMoments(Lf.view(H, W), P, R)
            elif log:
                mom.move(*[torch.cat(x) for x in zip(*log)])
            log = []
            mom.refit(models)
            cv = None
            if rnd == 1 and carve is not None:  # faces hidden in a segment get their own plane
                cv = _carve(Lf.view(H, W), P, models, sig, carve[0], prm, carve[1], carve[2], take,
                            Psub=mom.Ps if mom.sub == 2 else None)
                if cv is not None:
                    R2 = len(models)
                    ext = torch.ones(R2 - R, dtype=torch.bool, device=dev)
                    take = torch.cat([take, ext])
                    fixed = torch.cat([fixed, ~ext])
                    tk = torch.cat([take, torch.zeros(1, dtype=torch.bool, device=dev)])
                    mv = torch.cat([~fixed, torch.ones(1, dtype=torch.bool, device=dev)])
                    z = torch.zeros(R2 - R, dtype=torch.float64, device=dev)
                    mom.m0, mom.m1, mom.m2 = torch.cat([mom.m0, z]), torch.cat([mom.m1, z[:, None].expand(-1, 3)]), torch.cat([mom.m2, z[:, None, None].expand(-1, 3, 3)])
                    mom.R = R = R2
                    Lf[cv[0]] = cv[2]
                    mom.move(*cv)
                    mom.refit(models)
            if converged and cv is None:
                # the refit moved no plane by more than a small fraction of its noise (no segment
                # changed by more than _REFIT_TOL): the rings would move next to nothing
                break
        # model table in the points' dtype (residuals of sub-mm size at 1 m are fine in float32)
        mn, md = models.n.to(dt), models.d.to(dt)
        ms = (prm.k_px * models.s).to(dt)
        cand = front(Lf, H, W, tk, mv, R, Vf)
        if rnd == 0 and refits:
            log = []  # the first round's moves too (for the convergence test; the moments start afresh)
        n_ch = rings(Lf, cand, Pf, Vf, sg, jp, fixed, tk, mn, md, ms, prm.k_px, iters, H, W, R, log, probe)
        if rnd and n_ch == 0:
            break
        converged = bool(refits) and _moved_share(log, cnt, take) < _REFIT_TOL
    if refits:
        if mom is None:
            mom = _SubMoments(Lf.view(H, W), P, R)
        elif log:
            mom.move(*[torch.cat(x) for x in zip(*log)])
        mom.refit(models)
    return Lf.view(H, W)


def _carve(L: Tensor, P: Tensor, models: _Models, sig: Tensor, noise, prm: GRGParams, fx: float, c: int,
           take: Tensor, sub: int = 2, Psub: Tensor | None = None):
    """Faces hidden in a plane segment (a narrow face seen at a grazing angle, held by the plane it
    creases with), found on every ``sub``-th row and column: connected sets of a taking segment's
    pixels that lie on one side of its plane beyond ``k_rms`` pixel noise, at least half a block
    wide (``c / 2`` pixel footprints: a line fixes no plane) and with ``s_min / 2`` pixels, are
    fitted by a plane (errors-in-variables, as the segment's here); a set that is one plane within
    the noise whose normal the merge would not join to the segment's (apart by more than 3 predicted normal errors + 2 deg) becomes a plane
    segment of its own (its subsampled pixels: the seed the reclamation grows).
    Returns ``(pixels, old labels, new labels)`` (flat, full resolution) or ``None``."""
    import cv2
    from .cells import cos_incidence
    from .classify import _bin_moments

    H, W = L.shape
    R = len(models)
    dev = L.device
    Ls = L[::sub, ::sub]
    Hs, Ws = Ls.shape
    Lf = Ls.reshape(-1)
    Pf = P[:, ::sub, ::sub].reshape(3, -1) if Psub is None else Psub  # ``Psub``: that subsample, precomputed
    dt = P.dtype
    sg = sig[::sub, ::sub]
    from . import rings as _rk

    if dev.type == "cpu" and _rk.available():  # the two side masks in one compiled pass
        S2 = _rk.carve_sides_numba(Ls, Pf.view(3, Hs, Ws), sg, take, models.n, models.d, prm.k_rms)
        sides = [np.flatnonzero(S2[0]), np.flatnonzero(S2[1])]
        if sides[0].size + sides[1].size == 0:
            return None
    else:
        sel = flat_nonzero((Lf >= 0) & take[Lf.clamp_min(0)])
        if sel.numel() == 0:
            return None
        lab = Lf[sel]
        p = Pf[:, sel].T
        dot = (models.n.to(dt)[lab] * p).sum(1)
        r = dot + models.d.to(dt)[lab]
        ci = (dot.abs() * (p * p).sum(1).clamp_min(1e-24).rsqrt()).clamp_min(0.2)
        out = r.abs() > prm.k_rms * sg.reshape(-1)[sel] * ci
        if not bool(out.any()):
            return None
        sides = [sel[out & (r > 0)].cpu().numpy(), sel[out & (r < 0)].cpu().numpy()]
    cid_n = np.full(Hs * Ws, -1, np.int64)  # components by OpenCV (host), written at the set pixels only
    off = 0
    for pos in sides:
        mk = np.zeros(Hs * Ws, np.uint8)
        mk[pos] = 1
        nc, cc = cv2.connectedComponents(mk.reshape(Hs, Ws), connectivity=4)
        cid_n[pos] = cc.reshape(-1)[pos].astype(np.int64) - 1 + off
        off += nc - 1
    cid = torch.from_numpy(cid_n).to(dev)
    cs = torch.from_numpy(np.flatnonzero(cid_n >= 0)).to(dev)
    key = cid[cs] * R + Lf[cs]  # a component within one segment
    uk, inv, cnt = unique_keys(key, off * R, return_inverse=True, return_counts=True)
    big = cnt * sub * sub >= max(3 * sub * sub, prm.s_min // 2)
    if not bool(big.any()):
        return None
    keep = big[inv]
    cs, inv = cs[keep], inv[keep]
    _, inv = unique_keys(inv, int(big.numel()), return_inverse=True)
    uk = uk[big]
    C = int(uk.numel())
    f = float(sub * sub)
    m0, m1, m2 = _bin_moments(inv, Pf[:, cs].to(torch.float64), C)
    m0, m1, m2 = m0 * f, m1 * f, m2 * f
    # errors-in-variables planes (plane_from_moments, eiv): a hidden face is narrow (seen at a
    # grazing angle), and the depth noise tilts its PCA normal towards the segment's
    cn, cd, cmu, clam = plane_from_moments(m0, m1, m2, eiv=True)
    seg = uk % R
    csig = noise(cmu[:, 2]) * cos_incidence(cn, cmu)
    crms = clam[:, 0].sqrt()
    ok = (crms <= prm.k_rms * csig) & ((12.0 * clam[:, 1]).sqrt() >= 0.5 * c * cmu[:, 2] / fx)
    rn, _, rmu, rlam = plane_from_moments(models.m0[seg], models.m1[seg], models.m2[seg], eiv=True)
    rsig = noise(rmu[:, 2]) * cos_incidence(rn, rmu)
    dn_s = rsig / (models.m0[seg] * rlam[:, 1]).clamp_min(1e-18).sqrt()
    dn_c = csig / (m0 * clam[:, 1]).clamp_min(1e-18).sqrt()
    # predicted normal errors scaled like the seed test's (the frame's normal-noise calibration:
    # 1 where the independent-noise model holds, > 1 for spatially correlated sensor errors)
    nu_n = float(getattr(noise, "normal_scale", 1.0))  # a plain callable noise: the uncalibrated 1
    th = 3.0 * nu_n * (dn_s ** 2 + dn_c ** 2).sqrt() + math.radians(2.0)
    ok &= (cn * rn).sum(-1).abs() < torch.cos(th)
    if not bool(ok.any()):
        return None
    newid = torch.full((C,), -1, dtype=torch.long, device=dev)
    j = torch.nonzero(ok).squeeze(1)
    newid[j] = models.add_rows(PLANE, cn[j], cd[j], cmu[j], torch.zeros(j.numel(), dtype=torch.float64, device=dev),
                               m0[j], m1[j], m2[j], crms[j])
    nl = newid[inv]
    g = nl >= 0
    q = cs[g]
    full = (q // Ws) * sub * W + (q % Ws) * sub
    return full, Lf[q], nl[g]


#: median (angle between touching homogeneous blocks / predicted normal error) up to which the
#: predicted normal error is used as it is (ABW and the synthetic scenes: 1.5-2.6; Kinect 5-6.5)
_NU_N_REF = 3.0


def _normal_noise_scale(cs: Tensor, dn: Tensor, interior: Tensor, planar: Tensor) -> float:
    """``max(1, median(angle / dn) / _NU_N_REF)`` over the 4-neighbour pairs of homogeneous blocks
    (``cs (4,Hc,Wc)`` normal cosines to the neighbours, ``dn (Hc,Wc)`` predicted normal error in
    rad); 1 with fewer than 50 pairs."""
    nb_ok = torch.stack([_shift(planar, dy, dx, False) for dy, dx in _N4]) & interior[None]
    if int(nb_ok.sum()) < 50:
        return 1.0
    r = torch.acos(cs[nb_ok].clamp(-1.0, 1.0)) / dn.expand_as(cs)[nb_ok].clamp_min(1e-12)
    return max(1.0, float(r.median()) / _NU_N_REF)


def scaled_cell(cell: int, H: int, W: int) -> int:
    """Block size for an ``H x W`` image: ``cell`` is the size at 640x480, scaled with the square
    root of the pixel count, at least 4 (and at least 2 for tiny images)."""
    c = int(round(cell * math.sqrt(H * W / 307200.0)))
    return max(min(4, cell), c, 2)


def _seed_blocks(st, bmu: Tensor, blam: Tensor, bvec: Tensor, noise, prm: GRGParams):
    """The block tests of :func:`plane_stage` before its seed labelling, tensor form (any device;
    :func:`.rings._seed_blocks_kernel` is the same compiled): ``(sig_c, planar, interior)``
    ``(Hc,Wc)``; sets ``noise.normal_scale``."""
    brms = blam[..., 0].clamp_min(0).sqrt()
    zc = st.mu[0][..., 2]
    sig_c = noise(zc) * cos_incidence(st.normal[0], st.mu[0])
    planar = st.ok[0] & (st.rms[0] <= prm.k_rms * sig_c)
    allp = F.avg_pool2d(planar.to(torch.float64)[None, None], 3, stride=1, padding=1, count_include_pad=True)[0, 0] > 0.999
    sig_b = noise(bmu[0][..., 2]) * cos_incidence(bvec[0], bmu[0])
    interior = planar & allp & (brms[0] <= prm.k_rms * sig_b)
    # homogeneous normals too: every 4-neighbour block normal within 3 predicted normal errors
    # (delta_n = sigma / sqrt(n * lambda_mid)) of this block's normal (rejects curved surfaces
    # whose blocks are flat within the noise)
    dn = sig_c / (st.n[0] * st.lam[0][..., 1]).clamp_min(1e-18).sqrt()
    nrm0 = st.normal[0]
    nrm_t = nrm0.permute(2, 0, 1)
    cs = torch.stack([(_shift(nrm_t, dy, dx, 0.0).permute(1, 2, 0) * nrm0).sum(-1) for dy, dx in _N4])  # (4,Hc,Wc)
    # normal-noise calibration (like the depth-noise scale nu): the median angle between touching
    # homogeneous blocks in units of the predicted normal error is ~1.5-2.6 where the independent
    # noise model holds (ABW, the synthetic scenes); spatially correlated sensor errors (Kinect:
    # 5-6.5) tilt neighbouring blocks more, and the test then scales with the measured ratio
    nu_n = _normal_noise_scale(cs, dn, interior, planar)
    noise.normal_scale = nu_n  # the frame's normal-noise calibration (also used by the carving)
    th = (4.0 * dn * nu_n if nu_n > 1.0 else 4.0 * dn).clamp(math.radians(3.0), math.radians(20.0))
    interior &= (cs >= torch.cos(th)[None]).all(0)
    return sig_c, planar, interior


def plane_stage(P: Tensor, V: Tensor, prm: GRGParams, c: int, noise=None, tick=None):
    """Stages 1-5 on one frame (or a crop): cells, seeds, parallel growing, refinement merges,
    pixel borders. ``P (3,H,W)``, ``V (H,W)``. Returns labels ``(H,W)``, the model table, the
    noise model, the number of seeds and the per-pixel noise bound ``(H,W)``."""
    from scipy import ndimage
    from .graph import merge_cell_regions

    tick = tick or (lambda name: None)
    H, W = P.shape[-2:]
    dev = P.device
    st, bmu, blam, bvec = cell_prefix(P[None], V[None, None], c, compile=prm.compile)
    Hc, Wc = st.n.shape[1:]
    Hp, Wp = Hc * c, Wc * c
    if Hp == H and Wp == W and P.is_contiguous() and V.is_contiguous():  # whole blocks: no padded copy
        Pp, Vp = P, V
    else:
        Pp = F.pad(P, (0, Wp - W, 0, Hp - H))
        Vp = F.pad(V, (0, Wp - W, 0, Hp - H))
    tick("cells")
    from . import rings as _rk

    fast = dev.type == "cpu" and _rk.available() and st.mu.dtype == torch.float64
    mu_nr = st.mu[0].norm(dim=-1) if fast else None  # torch's norms (its rounding), for both compiled calls
    if noise is None:
        noise = estimate_noise(st, 0, prm.sigma_a, prm.sigma_0, mu_norm=mu_nr)
    args = noise.kernel_args() if hasattr(noise, "kernel_args") else None
    if fast and args is not None:
        # the block tests of _seed_blocks (noise bounds, planar and interior blocks, the normal-noise
        # scale, the homogeneous-normal test) in one compiled call: the same operations
        f = lambda t: t[0].contiguous().numpy()  # noqa: E731
        sig_c, planar, interior, nu_n = _rk._seed_blocks_kernel(
            f(st.mu), f(st.normal), f(st.ok), f(st.rms), f(st.n), f(st.lam), f(bmu), f(blam), f(bvec),
            mu_nr.numpy(), bmu[0].norm(dim=-1).numpy(), *args,  # torch's norms (its rounding)
            float(prm.k_rms), float(_NU_N_REF), math.radians(3.0), math.radians(20.0))
        sig_c, planar, interior = torch.from_numpy(sig_c), torch.from_numpy(planar), torch.from_numpy(interior)
        noise.normal_scale = float(nu_n)
    else:
        sig_c, planar, interior = _seed_blocks(st, bmu, blam, bvec, noise, prm)
    seeds, ns = ndimage.label(interior.cpu().numpy(), structure=[[0, 1, 0], [1, 1, 1], [0, 1, 0]])
    Lc = torch.from_numpy(seeds.astype(np.int64)).to(dev) - 1
    ms = _cell_moments(st, 0)
    models = _Models(dev)
    tick("seeds")
    if ns > 0:
        Lc = _grow_cells(Lc, planar, st.n[0], st.mu[0], st.normal[0], sig_c, ms, prm)
        tick("grow")
        Lc = merge_cell_regions(Lc, ms, st.mu[0], sig_c, noise, prm)
        tick("merge")
        R = int(Lc.max()) + 1
        m0, m1, m2, pn, pd, pmu, plam = _region_fit(Lc, *ms, R)
        models.s = plam[:, 0].sqrt()
        models.type = torch.zeros(R, dtype=torch.long, device=dev)
        models.n, models.d, models.o, models.r = pn, pd, pmu, torch.zeros(R, dtype=torch.float64, device=dev)
        models.m0, models.m1, models.m2 = m0, m1, m2
    sig_pad = noise(Pp[2])
    if not isinstance(sig_pad, Tensor) or sig_pad.dim() == 0:
        sig_pad = torch.as_tensor(sig_pad).expand(Hp, Wp)
    Lp = _pixel_borders(Lc, models, Pp, Vp, sig_pad, c, prm)
    L = Lp[:H, :W].contiguous()
    tick("pixels")
    return L, models, noise, int(ns), sig_pad[:H, :W]


# ------------------------------------------------------------------------------ the pipeline
def grg_frames(points: Tensor, valid: Tensor, K: Tensor, prm: GRGParams) -> list[FrameSeg]:
    """Run the GRG stages on a batch.

    Args:
        points: ``(B,3,H,W)`` camera-frame points (m); valid: ``(B,1,H,W)`` bool; K ``(B,3,3)``.
        prm: thresholds.
    Returns:
        one :class:`FrameSeg` per frame.
    """
    from .classify import leftovers, leftover_planes, merge_cylinder_strips, curved_plane_segments
    from .graph import merge_segments

    B, _, H, W = points.shape
    dev = points.device
    out = []
    for b in range(B):
        tm = {}
        t0 = time.perf_counter()

        def tick(name):
            nonlocal t0
            t1 = time.perf_counter()
            tm[name] = tm.get(name, 0.0) + (t1 - t0) * 1e3
            t0 = t1

        L, models, noise, ns, sig_pad = plane_stage(points[b].detach(), valid[b, 0], prm, scaled_cell(prm.cell, H, W), tick=tick)
        nu = noise.scale
        zpix = points[b, 2].detach()
        sigp = sig_pad
        jump = prm.jump_k * zpix / float(K[b, 0, 0]) + 6.0 * sigp
        n_cells = len(models)
        planes_only = prm.mode == "planes"
        if planes_only and not prm.resplit:  # what no plane explains: only its planar components become planes
            L = leftover_planes(L, points[b].detach(), valid[b, 0], models, noise, sigp, jump, prm)
        else:
            L = leftovers(L, points[b].detach(), valid[b, 0], models, noise, sigp, jump, prm, b)
        tick("curved")
        L = _fill(L, points[b].detach(), valid[b, 0], models, sigp, jump, prm)
        tick("fill")
        R = len(models)
        if R:
            # boundary reclamation (refits the planes from their pixels), then the final refinement
            # merge of touching plane segments on the refitted faces, all pairs, across 1-pixel gaps
            L = _reclaim(L, points[b].detach(), valid[b, 0], models, sigp, jump, prm, prm.reclaim_iters, prm.reclaim_refits,
                         carve=(noise, float(K[b, 0, 0]), scaled_cell(prm.cell, H, W)), probe=scaled_cell(prm.cell, H, W))
            tick("reclaim")
            mlut = merge_segments(L, models, points[b].detach(), sigp, jump, noise, prm, first_new=0 if prm.reclaim_iters > 0 else n_cells)
            tick("merge_final")
            if prm.classify:  # planar strips of one wide cylinder -> that cylinder
                L = relabel(L, mlut)
                L = merge_cylinder_strips(L, points[b].detach(), models, sigp, jump, prm)
                L = curved_plane_segments(L, points[b].detach(), models, sigp, noise, prm)  # a far cylinder grown as one plane
                R = len(models)
                mlut = torch.arange(R, device=dev)
                tick("cyl_strips")
        if R and prm.layers:  # plane segments holding two faces a step apart (layers.py)
            from .layers import split_layers

            if not torch.equal(mlut, torch.arange(R, device=dev)):  # the final merge's table, unless applied already
                L = relabel(L, mlut)
            L = split_layers(L, points[b].detach(), models, sigp, prm)
            R = len(models)
            mlut = torch.arange(R, device=dev)
            tick("layers")
        # size filter and compaction
        if R:
            cnt0 = label_sizes(L, R)
            cnt = torch.zeros_like(cnt0).index_add_(0, mlut, cnt0)
            keep = (cnt >= prm.s_min) | ((models.type == PLANE) & (cnt >= prm.s_min_plane))
            if planes_only:
                keep &= models.type == PLANE
            newid = torch.cumsum(keep.long(), 0) - 1
            newid = torch.where(keep, newid, torch.full_like(newid, -1))
            L = relabel(L, newid[mlut])
            kk = torch.nonzero(keep).squeeze(1)
            cnt_k = cnt[kk]
            if prm.connected and kk.numel():  # one segment per 4-connected piece (connectivity.py)
                from .connectivity import split_disconnected

                typ_k = models.type[kk]
                min_px = torch.where(typ_k == PLANE, min(prm.s_min, prm.s_min_plane), prm.s_min)
                bridge = None
                if prm.bridge_gap > 0:  # pieces of one plane across narrow gaps (NumPy / OpenCV, on the CPU)
                    from .connectivity import PlaneBridge

                    def npy(t):
                        return t.detach().cpu().numpy()

                    bridge = PlaneBridge(npy(points[b]), npy(valid[b, 0]), npy(sigp), models.rows(kk, "cpu"), prm.k_px,
                                         prm.bridge_gap, prm.bridge_rms)
                L, parent, cnt_k = split_disconnected(L, min_px, return_counts=True, bridge=bridge)
                kk = kk[parent]
            fs = FrameSeg(L, models.type[kk], models.n[kk], models.d[kk], models.o[kk], models.r[kk], {})
            fs.rms = models.s[kk]
            n_free = L.numel() - int(cnt_k.sum())  # pixels of no kept segment
            fs.counts = torch.cat([torch.tensor([n_free], dtype=cnt_k.dtype), cnt_k.cpu()]).numpy()
        else:
            e = torch.zeros(0, dtype=torch.float64, device=dev)
            fs = FrameSeg(L, torch.zeros(0, dtype=torch.long, device=dev), e.view(0, 3), e, e.view(0, 3), e, {})
        tick("finish")
        fs.noise = noise  # the frame's depth-noise model (describe: noise-corrected plane fits)
        fs.prm = prm  # the thresholds (describe: trimmed fits of strips)
        fs.meta = {"noise_scale": nu, "noise_bins": (noise.zk.tolist(), noise.nuk.tolist()), "n_seeds": int(ns), "times_ms": tm}
        out.append(fs)
    return out
