"""Cell-grid statistics for GRG: per-cell point moments, plane PCA and a data-driven noise level.

The image is cut into ``cell x cell`` pixel blocks (CAPE / PEAC style). Every block keeps its
pixel count, centroid and centred scatter matrix; a batched 3x3 eigen-decomposition gives the
cell plane (normal = smallest-eigenvalue eigenvector) and its RMS residual. These are the nodes of
the coarse stage of the parallel GRG formulation (see :mod:`env3d_torch.segmentation.grg`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["CellStats", "cell_stats", "sigma_model", "box_moments", "sym3_eig", "NoiseModel", "estimate_noise", "flat_nonzero", "lut_take", "unique_keys", "label_sizes", "relabel"]


def sym3_eig(C: Tensor) -> tuple[Tensor, Tensor]:
    """Closed-form eigenvalues (ascending, ``(...,3)``) and the smallest-eigenvalue eigenvector
    ``(...,3)`` of symmetric 3x3 matrices (trigonometric solution; vectorised, float64 advised).
    Much faster than ``torch.linalg.eigh`` for many tiny matrices."""
    a00, a11, a22 = C[..., 0, 0], C[..., 1, 1], C[..., 2, 2]
    a01, a02, a12 = C[..., 0, 1], C[..., 0, 2], C[..., 1, 2]
    q = (a00 + a11 + a22) / 3
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2 * p1
    p = (p2 / 6).clamp_min(1e-300).sqrt()
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    r = (det / (2 * p ** 3)).clamp(-1, 1)
    phi = torch.acos(r) / 3
    lmax = q + 2 * p * torch.cos(phi)
    lmin = q + 2 * p * torch.cos(phi + 2 * torch.pi / 3)
    lmid = 3 * q - lmax - lmin
    lam = torch.stack([lmin, lmid, lmax], -1)
    # eigenvector of lmin: cross products of rows of (C - lmin I)
    r0 = torch.stack([a00 - lmin, a01, a02], -1)
    r1 = torch.stack([a01, a11 - lmin, a12], -1)
    r2 = torch.stack([a02, a12, a22 - lmin], -1)
    c01, c02, c12 = torch.linalg.cross(r0, r1), torch.linalg.cross(r0, r2), torch.linalg.cross(r1, r2)
    n01, n02, n12 = (c01 * c01).sum(-1), (c02 * c02).sum(-1), (c12 * c12).sum(-1)
    v = torch.where((n01 >= n02)[..., None] & (n01 >= n12)[..., None], c01, torch.where((n02 >= n12)[..., None], c02, c12))
    nv = v.norm(dim=-1, keepdim=True)
    fallback = torch.zeros_like(v)
    fallback[..., 2] = 1
    v = torch.where(nv > 0, v / nv.clamp_min(1e-300), fallback)
    return lam, v


def flat_nonzero(mask: Tensor) -> Tensor:
    """Flat indices ``(N,)`` int64 (ascending) of the ``True`` entries of a bool tensor; on the CPU by
    NumPy (``np.flatnonzero`` is 2x faster than ``torch.nonzero`` on full images)."""
    if mask.device.type == "cpu":
        return torch.from_numpy(np.flatnonzero(mask.contiguous().numpy()))
    return torch.nonzero(mask.reshape(-1)).squeeze(1)


def unique_keys(key: Tensor, K: int, return_inverse: bool = False, return_counts: bool = False):
    """``torch.unique(key, sorted=True, return_inverse=..., return_counts=...)`` of int64 keys in
    ``[0, K)`` (e.g. label pairs ``lo * R + hi``). On the CPU, when ``K`` is at most
    ``max(2^16, 4 len(key))``, by one ``np.bincount`` instead of a sort (the same values: sorted
    unique keys, each key's index among them, their counts); otherwise, or for keys outside the
    range, torch's."""
    if key.device.type == "cpu" and key.dtype == torch.int64 and 0 < K <= max(1 << 16, 4 * key.numel()):
        k = key.contiguous().numpy().reshape(-1)
        if k.size and 0 <= k.min() and k.max() < K:
            cnt = np.bincount(k, minlength=K)
            uk = np.flatnonzero(cnt)
            out = [torch.from_numpy(uk)]
            if return_inverse:
                lut = np.zeros(K, np.int64)
                lut[uk] = np.arange(uk.size)
                out.append(torch.from_numpy(lut[k]).view(key.shape))
            if return_counts:
                out.append(torch.from_numpy(cnt[uk]))
            return out[0] if len(out) == 1 else tuple(out)
    return torch.unique(key, return_inverse=return_inverse, return_counts=return_counts)


def label_sizes(L: Tensor, R: int) -> Tensor:
    """Pixels per label ``(R,)`` int64 of the labels ``L`` (int64, ``-1`` none; labels ``>= R`` not
    counted): on the CPU one compiled pass (no shifted copy), else the ``bincount`` of ``L + 1``
    (NumPy's on the CPU: about twice as fast as torch's on a label image)."""
    if L.device.type == "cpu":
        from . import rings as _rk

        if _rk.available() and L.dtype == torch.int64:
            return torch.from_numpy(_rk._label_sizes_kernel(L.contiguous().numpy(), int(R)))
        return torch.from_numpy(np.bincount((L + 1).contiguous().numpy().reshape(-1), minlength=R + 1)[1:R + 1])
    return torch.bincount((L + 1).reshape(-1), minlength=R + 1)[1:R + 1]


def relabel(L: Tensor, table: Tensor) -> Tensor:
    """New labels ``table[L]`` of the labels ``L`` (int64, ``-1`` none, which stays ``-1``; every
    label below ``table``'s size); ``table (R,)`` int64 (entries may be ``-1``). ``lut_take`` of
    ``[-1, table]`` at ``L + 1``, on the CPU in one compiled pass (no shifted copy)."""
    if L.device.type == "cpu" and table.device.type == "cpu" and L.dtype == torch.int64 and table.dtype == torch.int64:
        from . import rings as _rk

        if _rk.available():
            return torch.from_numpy(_rk._remap_kernel(L.contiguous().numpy(), table.contiguous().numpy()))
    return lut_take(torch.cat([torch.full((1,), -1, dtype=table.dtype, device=table.device), table]), L + 1)


def pixels_in(lut: Tensor, lab: Tensor) -> Tensor:
    """``flat_nonzero(lut_take(lut, lab))``: ascending flat indices ``(N,)`` of the entries of
    ``lab`` (int64) whose table entry ``lut`` (bool, 1-D) is true; on the CPU in one compiled pass."""
    if lut.device.type == "cpu" and lab.device.type == "cpu":
        from . import rings as _rk

        if _rk.available():
            return torch.from_numpy(_rk._pixels_in_kernel(lab.contiguous().numpy(), lut.contiguous().numpy()))
    return flat_nonzero(lut_take(lut, lab))


def lut_take(lut: Tensor, idx: Tensor) -> Tensor:
    """``lut[idx]`` for a 1-D table and an index tensor of any shape; on the CPU by ``np.take``
    (3x faster than torch's gather on full label images)."""
    if lut.device.type == "cpu" and idx.device.type == "cpu":
        return torch.from_numpy(np.take(lut.numpy(), idx.numpy()))
    return lut[idx]


def cos_incidence(n: Tensor, p: Tensor, floor: float = 0.2) -> Tensor:
    """``|n . p| / |p|`` (cosine between a surface normal and the viewing ray), at least ``floor``:
    depth noise ``sigma_z`` appears as ``sigma_z * cos`` perpendicular to a plane."""
    return ((n * p).sum(-1).abs() / torch.linalg.vector_norm(p, dim=-1).clamp_min(1e-12)).clamp_min(floor)


def sigma_model(z: Tensor, sigma_a: float, sigma_0: float) -> Tensor:
    """Structured-light depth noise bound ``sigma(z) = sigma_0 + sigma_a z^2`` (metres)."""
    return sigma_0 + sigma_a * z * z


class NoiseModel:
    """Per-frame depth noise ``sigma_eff(z) = nu(z) (sigma_0 + sigma_a z^2)`` with ``nu(z)``
    piecewise linear between depth bins (estimated from the block residuals of the frame)."""

    def __init__(self, zk: Tensor, nuk: Tensor, sigma_a: float, sigma_0: float):
        self.zk, self.nuk = zk, nuk
        self.sigma_a, self.sigma_0 = sigma_a, sigma_0
        #: normal-noise calibration of the frame (set by the plane stage's seed test; 1 = the
        #: independent-noise prediction of block normals holds)
        self.normal_scale = 1.0

    @property
    def scale(self) -> float:
        return float(self.nuk.median())

    def kernel_args(self):
        """``(zk, nuk, sigma_a, sigma_0)`` as the compiled kernels take them (contiguous float64
        NumPy bins, Python floats), or ``None`` when the bins are not float64 CPU tensors (the
        kernels then do not reproduce the tensor code)."""
        if not all(t.dtype == torch.float64 and t.device.type == "cpu" for t in (self.zk, self.nuk)):
            return None
        return self.zk.contiguous().numpy(), self.nuk.contiguous().numpy(), float(self.sigma_a), float(self.sigma_0)

    def nu(self, z: Tensor) -> Tensor:
        zk, nk = self.zk.to(z.dtype), self.nuk.to(z.dtype)
        if zk.numel() == 1:
            return nk[0]
        if z.numel() > 4096 and not z.requires_grad:
            # large inputs (noise images): the same interpolation as a sum of clamped ramps (a few
            # elementwise passes instead of a search and gathers)
            zl, nl = self.zk.tolist(), self.nuk.tolist()
            out = torch.full_like(z, nl[0])
            buf = torch.empty_like(z)
            for j in range(len(zl) - 1):
                if zl[j + 1] > zl[j]:
                    torch.clamp(z, zl[j], zl[j + 1], out=buf)
                    out.add_(buf.sub_(zl[j]).mul_((nl[j + 1] - nl[j]) / (zl[j + 1] - zl[j])))
            return out
        i = torch.searchsorted(zk, z.contiguous()).clamp(1, zk.numel() - 1)
        z0, z1 = zk[i - 1], zk[i]
        w = ((z - z0) / (z1 - z0).clamp_min(1e-12)).clamp(0, 1)
        return nk[i - 1] * (1 - w) + nk[i] * w

    def __call__(self, z: Tensor) -> Tensor:
        if z.dtype == torch.float64 and z.device.type == "cpu" and 0 < z.numel() <= 4096 and not z.requires_grad:
            from . import rings as _rk

            args = self.kernel_args()
            if args is not None and _rk.available():  # the segment tables' many small calls: the same operations compiled
                out = _rk._noise_kernel(z.contiguous().reshape(-1).numpy(), *args, False)
                return torch.from_numpy(out).view(z.shape)
        if z.numel() > 4096 and z.device.type == "cpu" and z.dtype in (torch.float32, torch.float64) and not z.requires_grad:
            from . import rings as _rk

            if _rk.available():  # noise images: the tensor code's operations in one compiled pass
                return self._image(z, _rk)
        return self.nu(z) * sigma_model(z, self.sigma_a, self.sigma_0)

    def _image(self, z: Tensor, _rk) -> Tensor:
        """``self(z)`` for a large CPU ``z`` by :func:`.rings._noise_image_kernel`: the ramps of
        :meth:`nu` and the noise bound with their scalars in ``z``'s dtype, as the tensor ops
        round them (the same values)."""
        dt = np.float32 if z.dtype == torch.float32 else np.float64
        zl, nl = self.zk.tolist(), self.nuk.tolist()
        ramps = [(zl[j], zl[j + 1], (nl[j + 1] - nl[j]) / (zl[j + 1] - zl[j])) for j in range(len(zl) - 1) if zl[j + 1] > zl[j]]
        lo, hi, sl = (np.array([r[i] for r in ramps], dt) for i in range(3))
        c = np.array([nl[0], self.sigma_a, self.sigma_0], dt)  # (one bin: nu is that bin's value)
        out = _rk._noise_image_kernel(z.contiguous().reshape(-1).numpy(), lo, hi, sl, c)
        return torch.from_numpy(out).view(z.shape)


def estimate_noise(st: "CellStats", b: int, sigma_a: float, sigma_0: float, q: float = 0.6, n_bins: int = 4,
                   lo: float = 0.05, hi: float = 4.0, mu_norm: Tensor | None = None) -> NoiseModel:
    """Noise model of frame ``b``: in each depth-quantile bin of the filled blocks, the ``q``-quantile
    of ``rms / sigma_model(z)`` (planar blocks dominate the low quantiles). ``mu_norm``: the
    caller's ``st.mu[b].norm(dim=-1)`` ``(Hc,Wc)``, when it has them (the compiled path uses them)."""
    dev = st.n.device
    from . import rings as _rk

    if dev.type == "cpu" and st.mu.dtype == torch.float64 and _rk.available():  # the same steps in one compiled call
        f = lambda t: t[b].contiguous().numpy()  # noqa: E731
        nr = st.mu[b].norm(dim=-1) if mu_norm is None else mu_norm  # torch's norms (its rounding), as below
        zk, nuk = _rk._estimate_noise_kernel(f(st.mu), f(st.normal), f(st.rms), f(st.n), f(st.ok), nr.numpy(), float(sigma_a),
                                             float(sigma_0), float(q), int(n_bins), float(lo), float(hi))
        if zk.size == 0:
            one = torch.ones(1, dtype=torch.float64, device=dev)
            return NoiseModel(one, one, sigma_a, sigma_0)
        return NoiseModel(torch.from_numpy(zk), torch.from_numpy(nuk), sigma_a, sigma_0)
    ok = st.ok[b] & (st.n[b] > 0)
    if not bool(ok.any()):
        one = torch.ones(1, dtype=torch.float64, device=dev)
        return NoiseModel(one, one, sigma_a, sigma_0)
    z = st.mu[b][..., 2][ok]
    mu = st.mu[b][ok]
    # the plane residual is perpendicular; depth noise projects onto the normal by |cos(incidence)|
    cos_i = ((st.normal[b][ok] * mu).sum(-1).abs() / mu.norm(dim=-1).clamp_min(1e-12)).clamp_min(0.2)
    ratio = st.rms[b][ok] / (sigma_model(z, sigma_a, sigma_0) * cos_i)
    nb = n_bins if z.numel() >= 40 * n_bins else 1
    if nb == 1:
        return NoiseModel(z.median().reshape(1), torch.quantile(ratio, q).clamp(lo, hi).reshape(1), sigma_a, sigma_0)
    zs, order = torch.sort(z)
    rs = ratio[order]
    chunks_z, chunks_r = torch.tensor_split(zs, nb), torch.tensor_split(rs, nb)
    zk = torch.stack([c.median() for c in chunks_z])
    nuk = torch.stack([torch.quantile(c, q) for c in chunks_r]).clamp(lo, hi)
    if float(nuk.max() / nuk.min()) < 1.3:  # one scale explains all depths: keep it simple (and fast)
        return NoiseModel(z.median().reshape(1), torch.quantile(ratio, q).clamp(lo, hi).reshape(1), sigma_a, sigma_0)
    return NoiseModel(zk, nuk, sigma_a, sigma_0)


@dataclass
class CellStats:
    """Per-cell statistics, all ``(B, Hc, Wc, ...)`` float64 (``n`` float64 counts).

    Attributes:
        n: pixel counts; mu: ``(...,3)`` centroids; cov: ``(...,3,3)`` centred scatter / n;
        normal: ``(...,3)`` plane normal towards the camera; rms: RMS plane residual (m);
        lam: ``(...,3)`` eigenvalues ascending; ok: enough valid pixels. raw: ``None`` or the
        blocks' raw moments ``(n ok, n mu (...,3), n (cov + mu mu^T) (...,3,3))``, zero where not
        ``ok`` (:func:`.grg._cell_moments`; the compiled pass gives them).
    """

    n: Tensor
    mu: Tensor
    cov: Tensor
    normal: Tensor
    rms: Tensor
    lam: Tensor
    ok: Tensor
    cell: int
    raw: tuple | None = None


def _pad(x: Tensor, cell: int) -> Tensor:
    H, W = x.shape[-2:]
    ph, pw = (-H) % cell, (-W) % cell
    if ph or pw:
        x = F.pad(x, (0, pw, 0, ph))
    return x


def cell_stats(points: Tensor, valid: Tensor, cell: int, min_fill: float = 0.75) -> CellStats:
    """Moments and plane PCA of ``cell x cell`` blocks.

    Args:
        points: ``(B, 3, H, W)`` camera-frame points (m).
        valid: ``(B, 1, H, W)`` bool.
        cell: block size in pixels.
        min_fill: minimum share of valid pixels for a block to count.
    """
    # float64 throughout: a block's centred scatter from float32 sums loses ~1e-3 of a millimetre
    # RMS (the scatter is a small difference of large moments), which flips block decisions against
    # the compiled path (rings._cell_moments_kernel, float64 sums) on the CPU
    P = _pad(points.detach().to(torch.float64), cell)
    V = _pad(valid.to(P.dtype), cell)
    B, _, Hp, Wp = P.shape
    Hc, Wc = Hp // cell, Wp // cell
    Pr = P.view(B, 3, Hc, cell, Wc, cell)
    Vr = V.view(B, 1, Hc, cell, Wc, cell)
    # block sums by average pooling (a vectorised kernel, ~2x faster than a strided reshape-sum)
    nf = (F.avg_pool2d(V, cell)[:, 0] * (cell * cell)).round()  # (B,Hc,Wc)
    s1 = F.avg_pool2d(P * V, cell) * (cell * cell)  # (B,3,Hc,Wc)
    mu_f = s1 / nf.clamp_min(1)[:, None]
    D = (Pr - mu_f[:, :, :, None, :, None]) * Vr  # centred on the block mean
    Dm = D.permute(0, 2, 4, 1, 3, 5).reshape(B, Hc, Wc, 3, cell * cell)
    cov = (Dm @ Dm.transpose(-1, -2)) / nf.clamp_min(1)[..., None, None]
    return _cell_planes(nf, mu_f.permute(0, 2, 3, 1), cov, cell, min_fill)


def _cell_planes(n: Tensor, mu: Tensor, cov: Tensor, cell: int, min_fill: float) -> CellStats:
    """Block planes from counts ``n (B,Hc,Wc)``, centroids ``mu (B,Hc,Wc,3)`` and centred scatters
    ``cov (B,Hc,Wc,3,3)`` (float64): eigen solution, normal towards the camera, RMS residual."""
    ok = n >= min_fill * cell * cell
    eye = torch.eye(3, dtype=cov.dtype, device=cov.device)
    lam, nrm = sym3_eig(torch.where(ok[..., None, None], cov, eye))
    nrm = nrm * torch.where((nrm * mu).sum(-1, keepdim=True) > 0, -1.0, 1.0)
    rms = lam[..., 0].clamp_min(0).sqrt()
    return CellStats(n=n, mu=mu, cov=cov, normal=nrm, rms=rms, lam=lam, ok=ok, cell=cell)


def box_moments(st: CellStats) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of the 3x3 cell neighbourhood of each cell (only ``ok`` cells contribute).

    Returns ``n (B,Hc,Wc)``, ``mu (B,Hc,Wc,3)``, ``cov (B,Hc,Wc,3,3)`` of the union.
    """
    w = st.n * st.ok
    mu = st.mu
    # raw second moments relative to each cell's own centroid are not shift invariant; use the
    # parallel-axis form relative to a common local origin (the centre cell's centroid).
    B, Hc, Wc = w.shape
    S0 = w
    S1 = mu * w[..., None]
    S2 = (st.cov + mu[..., :, None] * mu[..., None, :]) * w[..., None, None]
    stack = torch.cat([S0[..., None], S1, S2.reshape(B, Hc, Wc, 9)], -1).permute(0, 3, 1, 2)
    pooled = F.avg_pool2d(stack, 3, stride=1, padding=1, count_include_pad=True) * 9.0
    pooled = pooled.permute(0, 2, 3, 1)
    n = pooled[..., 0]
    m = pooled[..., 1:4] / n.clamp_min(1e-12)[..., None]
    c = pooled[..., 4:].reshape(B, Hc, Wc, 3, 3) / n.clamp_min(1e-12)[..., None, None] - m[..., :, None] * m[..., None, :]
    return n, m, c


# ------------------------------------------------------------------- compiled fast path (no grad)
def _cell_prefix_kernel(P: Tensor, V: Tensor, cell: int, min_fill: float):
    """The dense prefix of the plane stage on one frame, as one graph for ``torch.compile``:
    :func:`cell_stats` of ``P (1,3,H,W)`` / ``V (1,1,H,W)`` float64 0/1, :func:`box_moments` and the 3x3 eigen
    solutions of the block neighbourhoods. Same formulas as the eager functions; the block sums are
    reshape-sums (fused reductions) instead of pooling and small matrix products."""
    Pp = _pad(P.to(torch.float64), cell)[0]  # float64 sums, as cell_stats and the numba passes
    Vp = _pad(V, cell)[0]  # float64 (a bool -> float cast inside the graph defeats vectorisation)
    _, Hp, Wp = Pp.shape
    Hc, Wc = Hp // cell, Wp // cell
    Pr = Pp.view(3, Hc, cell, Wc, cell)
    Vr = Vp.view(1, Hc, cell, Wc, cell)
    nf = Vr.sum((2, 4))  # (1,Hc,Wc) exact small integers
    mu_f = (Pr * Vr).sum((2, 4)) / nf.clamp_min(1)
    D = (Pr - mu_f[:, :, None, :, None]) * Vr
    q = [(D[i] * D[j]).sum((1, 3)) for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))]
    n = nf[0]
    inv = 1.0 / n.clamp_min(1)
    c00, c01, c02, c11, c12, c22 = (x * inv for x in q)
    cov = torch.stack([c00, c01, c02, c01, c11, c12, c02, c12, c22], -1).view(1, Hc, Wc, 3, 3)
    st = _cell_planes(n[None], mu_f.permute(1, 2, 0)[None], cov, cell, min_fill)
    _, bmu, bcov = box_moments(st)
    blam, bvec = sym3_eig(bcov)
    return st.n, st.mu, st.cov, st.normal, st.rms, st.lam, st.ok, bmu, blam, bvec


#: ``compile=None``: the compiled kernel from the COMPILE_AFTER-th frame of one size in a process
#: (it saves ~7 ms per 640x480 frame; its first compile costs 5-8 s with inductor's disk cache,
#: 15-30 s without): one-off calls stay eager, runs of frames get it
COMPILE_AFTER = 3


def cell_prefix(P: Tensor, V: Tensor, cell: int, min_fill: float = 0.75, compile: bool | None = None):
    """:func:`cell_stats`, then :func:`box_moments` and :func:`sym3_eig` of the 3x3 block
    neighbourhoods, for one frame.

    Args:
        P: ``(1,3,H,W)`` points (m), detached; V: ``(1,1,H,W)`` bool.
        cell: block size (px). compile: ``None`` = on the CPU with numba the compiled numba
            passes (:func:`.rings.cell_prefix_numba`: within ~1-2 ms of the inductor kernel at
            640x480, ``benchmarks/bench_segmentation_kernels.py``, and no 5-8 s compile per frame size);
            otherwise the compiled (inductor) kernel for frames of at least
            :func:`env3d_torch._compile.min_pixels` pixels from the :data:`COMPILE_AFTER`-th call
            with that frame size; ``True`` = the inductor kernel from the first call (any size),
            ``False`` = eager (numba on the CPU when available).
    Returns:
        ``(st, bmu (1,Hc,Wc,3), blam (1,Hc,Wc,3), bvec (1,Hc,Wc,3))``, float64.
    """
    from .._compile import call_compiled, min_pixels
    from . import rings as _rk

    H, W = P.shape[-2:]
    numba_cpu = P.device.type == "cpu" and _rk.available()
    use = (H * W >= min_pixels() and not numba_cpu) if compile is None else bool(compile)
    out = None
    if use and not P.requires_grad:
        out = call_compiled("grg_cells", (H, W, P.dtype, P.device.type, int(cell), float(min_fill)),
                            _cell_prefix_kernel, P.contiguous(), V.to(torch.float64), int(cell), float(min_fill),
                            after=1 if compile else COMPILE_AFTER)
    if out is not None:
        n, mu, cov, nrm, rms, lam, ok, bmu, blam, bvec = out
        return CellStats(n=n, mu=mu, cov=cov, normal=nrm, rms=rms, lam=lam, ok=ok, cell=int(cell)), bmu, blam, bvec
    if numba_cpu:  # the same statistics in two compiled passes (float64 sums)
        return _rk.cell_prefix_numba(P.detach(), V.bool(), int(cell), float(min_fill))
    st = cell_stats(P, V, cell, min_fill)
    _, bmu, bcov = box_moments(st)
    blam, bvec = sym3_eig(bcov)
    return st, bmu, blam, bvec
