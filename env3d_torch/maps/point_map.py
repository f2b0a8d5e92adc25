"""Point map (PK): a sparse voxel grid in torch with dynamic update (A1, A4) and deltas (A7).

Voxels are addressed by hashed ``int64`` keys: integer voxel indices ``(ix, iy, iz) =
floor(p / voxel)`` are offset by ``2**20`` and packed into 21 bits each (``ix`` highest,
``iz`` lowest), so the grid spans ``+-2**20`` voxels per axis (about +-10 km at 1 cm).
The map keeps its keys sorted; every update is a vectorised ``torch.unique`` /
``index_add_`` / ``searchsorted`` over the keys (no Python loop over points or voxels).

Per voxel the map stores the number of points that fell into it, the running sum of those
points (float64, so the centroid stays exact over long runs), the running sum of colours,
a miss counter for carving and the map version at which the voxel was (re)created.
"""
from __future__ import annotations

import pathlib
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .._checks import check_float, check_int, check_positive, check_shape, check_tensor

__all__ = ["PointMap", "pack_keys", "unpack_keys", "voxelize"]

_BITS = 21
_OFF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1
_STATE = ("_keys", "_count", "_sum", "_csum", "_ccount", "_miss", "_born", "_cent", "_slot")
_SLOTS = 64  # number of carving slots (carve_subsample <= _SLOTS)


def _slot_of(keys: Tensor) -> Tensor:
    """A per-voxel pseudo-random slot in ``[0, 64)`` (int16) from the key: stable across
    insertions and removals, so round-robin carving reaches every voxel."""
    h = (keys * 0x9E3779B1) & 0x7FFFFFFFFFFF
    return ((h >> 20) % _SLOTS).to(torch.int16)


def pack_keys(idx: Tensor) -> Tensor:
    """Integer voxel indices ``(N, 3)`` int64 -> packed keys ``(N,)`` int64.

    Raises:
        ValueError: an index outside ``[-2**20, 2**20)``.
    """
    check_tensor(idx, "idx")
    check_shape(idx, "idx", (None, 3))
    idx = idx.to(torch.int64)
    if idx.numel() and (idx.min() < -_OFF or idx.max() >= _OFF):
        raise ValueError(f"idx: voxel indices must lie in [-{_OFF}, {_OFF}) (point too far from the origin)")
    u = idx + _OFF
    return (u[:, 0] << (2 * _BITS)) | (u[:, 1] << _BITS) | u[:, 2]


def unpack_keys(keys: Tensor) -> Tensor:
    """Packed keys ``(N,)`` int64 -> integer voxel indices ``(N, 3)`` int64."""
    check_tensor(keys, "keys")
    keys = keys.to(torch.int64)
    ix = (keys >> (2 * _BITS)) & _MASK
    iy = (keys >> _BITS) & _MASK
    iz = keys & _MASK
    return torch.stack([ix, iy, iz], -1) - _OFF


def _keys_of(points: Tensor, voxel: float) -> Tensor:
    return pack_keys(torch.floor(points.detach().to(torch.float64) / voxel).to(torch.int64))


def voxelize(points: Tensor, voxel: float = 0.01, colors: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """Functional voxel-grid downsampling (one frame), differentiable w.r.t. ``points``.

    Args:
        points: ``(N, 3)`` float, metres (non-finite rows are dropped).
        voxel: edge length in metres.
        colors: optional ``(N, 3)`` RGB in ``[0, 1]``.

    Returns:
        ``keys (V,)`` int64 sorted, ``centroids (V, 3)`` (dtype of ``points``, keeps the graph),
        ``counts (V,)`` int64, ``mean colours (V, 3)`` or ``None``.
    """
    check_float(points, "points")
    check_shape(points, "points", (None, 3))
    voxel = check_positive(voxel, "voxel")
    ok = torch.isfinite(points).all(-1)
    if not bool(ok.all()):
        points = points[ok]
        colors = colors[ok] if colors is not None else None
    keys = _keys_of(points, voxel)
    uk, inv, cnt = torch.unique(keys, sorted=True, return_inverse=True, return_counts=True)
    sums = torch.zeros(uk.shape[0], 3, dtype=points.dtype, device=points.device).index_add(0, inv, points)
    cent = sums / cnt.to(points.dtype)[:, None]
    col = None
    if colors is not None:
        col = torch.zeros(uk.shape[0], 3, dtype=colors.dtype, device=colors.device).index_add(0, inv, colors)
        col = col / cnt.to(colors.dtype)[:, None]
    return uk, cent, cnt, col


class PointMap:
    """Sparse voxel point map with carving and versioned deltas.

    Args:
        voxel: voxel edge length, metres (SPEC 4.8: 1 cm).
        carve_margin: a voxel loses support when it lies more than this many metres in front
            of the measured depth of the pixel it projects to (the ray passed through it).
        miss_limit: number of such misses after which a voxel is removed (a voxel seen again
            on a surface, ``|z - depth| <= carve_margin``, has its misses reset).
        carve_window: odd window (pixels) over which the smallest valid measured depth is used
            by :meth:`carve`, so voxels at depth edges are not carved by their background.
        max_range: points farther than this from the camera are not integrated, metres
            (SPEC 3: passthrough z < 5 m).
        stride: integrate every ``stride``-th pixel row and column of image input (speed; the
            pixel footprint ``z / f`` is 2 mm at 1 m for a Kinect, so 2–4 keeps 1 cm voxels dense).
        carve_subsample: each :meth:`carve` call tests one of ``carve_subsample`` fixed voxel
            subsets (pseudo-random by key hash, stable under insertions/removals; the subset
            cycles from call to call, <= 64), so a
            voxel is tested once per ``carve_subsample`` calls and carving costs ``V /
            carve_subsample`` projections (speed; 1 = every voxel every call).
        device: torch device of the map state (default CPU).
        dtype: float dtype (or its name, e.g. ``"float32"``) of the returned points (state sums
            are float64).
    """

    def __init__(
        self,
        voxel: float = 0.01,
        carve_margin: float = 0.05,
        miss_limit: int = 2,
        carve_window: int = 3,
        max_range: float = 5.0,
        stride: int = 1,
        carve_subsample: int = 1,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        self.voxel = check_positive(voxel, "voxel")
        self.carve_margin = check_positive(carve_margin, "carve_margin", allow_zero=True)
        self.miss_limit = check_int(miss_limit, "miss_limit", minimum=1)
        self.carve_window = check_int(carve_window, "carve_window", minimum=1)
        if self.carve_window % 2 != 1:
            raise ValueError(f"carve_window must be odd, got {carve_window}")
        self.max_range = check_positive(max_range, "max_range")
        self.stride = check_int(stride, "stride", minimum=1)
        self.carve_subsample = check_int(carve_subsample, "carve_subsample", minimum=1)
        if self.carve_subsample > _SLOTS:
            raise ValueError(f"carve_subsample must be <= {_SLOTS}, got {carve_subsample}")
        if isinstance(dtype, str):
            dtype = getattr(torch, dtype.replace("torch.", ""), None)
        if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise TypeError(f"dtype must be a floating torch.dtype, got {dtype}")
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype = dtype
        dev = self.device
        self._keys = torch.zeros(0, dtype=torch.int64, device=dev)
        self._count = torch.zeros(0, dtype=torch.int64, device=dev)
        self._sum = torch.zeros(0, 3, dtype=torch.float64, device=dev)
        self._csum = torch.zeros(0, 3, dtype=torch.float64, device=dev)
        self._ccount = torch.zeros(0, dtype=torch.int64, device=dev)
        self._miss = torch.zeros(0, dtype=torch.int64, device=dev)
        self._born = torch.zeros(0, dtype=torch.int64, device=dev)
        self._cent = torch.zeros(0, 3, dtype=torch.float32, device=dev)  # centroid cache (carving)
        self._slot = torch.zeros(0, dtype=torch.int16, device=dev)  # round-robin carving slot
        self._carves = 0
        self._removed: list[tuple[int, Tensor]] = []
        self.version = 0
        self.remote_version = 0  # last version of the peer applied here (operator side)

    # ------------------------------------------------------------------ properties
    @property
    def num_voxels(self) -> int:
        """Number of occupied voxels."""
        return int(self._keys.shape[0])

    @property
    def keys(self) -> Tensor:
        """``(V,)`` int64 sorted packed voxel keys (a copy)."""
        return self._keys.clone()

    def __len__(self) -> int:
        return self.num_voxels

    def __repr__(self) -> str:
        return f"PointMap(voxel={self.voxel}, num_voxels={self.num_voxels}, version={self.version})"

    # ------------------------------------------------------------------ integration
    def integrate(self, points: Any, T_wc: Tensor | None = None, colors: Tensor | None = None) -> int:
        """Add points to the map.

        Args:
            points: world points ``(N, 3)`` (metres), or a :class:`~env3d_torch.Frames` batch
                (then ``T_wc`` is required), or camera points ``(B, 3, H, W)`` with ``T_wc``.
            T_wc: ``(4, 4)`` or ``(B, 4, 4)`` camera-to-world poses (with frames / camera points).
                With world points ``(N, 3)`` it must be ``None``.
            colors: ``(N, 3)`` RGB in ``[0,1]`` for world points; frames use their own colour.

        Returns:
            The new map version.

        Raises:
            TypeError / ValueError: wrong types, shapes or batch sizes.
        """
        from ..frames import Frames

        if isinstance(points, Frames):
            from ..camera import pixel_rays

            s = self.stride
            depth = points.depth.detach()
            rays = pixel_rays(points.K.detach().to(depth.dtype), depth.shape[2], depth.shape[3])
            if s > 1:  # subsample before unprojecting: the cost scales with the kept pixels
                depth, rays = depth[..., ::s, ::s], rays[..., ::s, ::s]
            valid = points.valid[..., ::s, ::s] if s > 1 else points.valid
            col = points.color if colors is None else colors
            if col is not None and col.dim() == 4 and s > 1:
                col = col[..., ::s, ::s]
            return self._integrate_camera(depth * rays, valid, T_wc, col, subsampled=True, finite=True)
        check_float(points, "points")
        if points.dim() == 4:
            check_points(points)
            valid = (points != 0).any(1, keepdim=True)
            return self._integrate_camera(points, valid, T_wc, colors)
        check_shape(points, "points", (None, 3))
        if T_wc is not None:
            raise TypeError("T_wc must be None when points are world points (N, 3); pass camera images (B,3,H,W) or Frames instead")
        if colors is not None:
            check_float(colors, "colors")
            check_shape(colors, "colors", (points.shape[0], 3))
        return self._add(points, colors)

    def _integrate_camera(
        self, pts: Tensor, valid: Tensor, T_wc: Tensor | None, colors: Tensor | None,
        subsampled: bool = False, finite: bool = False,
    ) -> int:
        """Camera points ``(B,3,H,W)`` + ``valid (B,1,H,W)`` + poses -> one sparse update.

        One pass in the input dtype (float32 by default): mask, rigid transform of all frames
        with one batched matmul, voxel keys, grouping (``np.unique`` on CPU, ``torch.unique``
        elsewhere), float64 sums, merge.
        """
        if T_wc is None:
            raise TypeError("T_wc is required with camera-frame input (Frames or (B,3,H,W) points)")
        if self.stride > 1 and not subsampled:
            s = self.stride
            pts, valid = pts[..., ::s, ::s], valid[..., ::s, ::s]
            if colors is not None and colors.dim() == 4:
                colors = colors[..., ::s, ::s]
        B = pts.shape[0]
        T = _as_poses(T_wc, B).to(pts.device)
        if colors is not None:
            check_float(colors, "colors")
            if colors.dim() != 4 or colors.shape[0] != B or colors.shape[1] != 3 or colors.shape[2:] != pts.shape[2:]:
                raise ValueError(f"colors must have shape {(B, 3) + tuple(pts.shape[2:])}, got {tuple(colors.shape)}")
        self.version += 1
        flat = pts.detach().reshape(B, 3, -1)
        v = valid.reshape(B, -1) & ((flat * flat).sum(1) < self.max_range**2)
        if not finite:
            v &= torch.isfinite(flat).all(1)
        R = T[:, :3, :3].to(flat.dtype)
        t = T[:, :3, 3:].to(flat.dtype)
        Pw = torch.baddbmm(t, R, flat)  # (B, 3, HW) world points, input dtype
        idx = torch.nonzero(v.reshape(-1)).flatten()  # frame * HW + pixel
        if idx.numel() == 0:
            return self.version
        # rows x, y, z of the kept points: (3, M), contiguous per coordinate
        P3 = (Pw[0] if B == 1 else Pw.transpose(0, 1).reshape(3, -1)).index_select(1, idx)
        C3 = None
        if colors is not None:
            c = colors.detach().reshape(B, 3, -1)
            C3 = (c[0] if B == 1 else c.transpose(0, 1).reshape(3, -1)).index_select(1, idx)
            ok = torch.isfinite(C3).all(0)
            if not bool(ok.all()):
                P3, C3 = P3[:, ok], C3[:, ok]
        keys = _pack_rows(P3, self.voxel)
        self._add_keys(keys, P3, C3)
        return self.version

    def _add(self, P: Tensor, C: Tensor | None, checked: bool = False, bump: bool = True) -> int:
        if bump:
            self.version += 1
        P = P.detach().to(self.device)
        if C is not None:
            C = C.detach().to(self.device)
        if not checked or C is not None:
            ok = torch.isfinite(P).all(-1)
            if C is not None:
                ok &= torch.isfinite(C).all(-1)
            if not bool(ok.all()):
                P = P[ok]
                C = C[ok] if C is not None else None
        if P.shape[0] == 0:
            return self.version
        keys = _pack_rows(P.T, self.voxel)
        self._add_keys(keys, P.T, None if C is None else C.T)
        return self.version

    def _add_keys(self, keys: Tensor, P3: Tensor, C3: Tensor | None) -> None:
        """Group points ``P3 (3, M)`` (colours ``C3 (3, M)``) by their keys ``(M,)`` and merge."""
        uk, inv, cnt = _group(keys)
        U = uk.shape[0]
        if self.device.type == "cpu":  # np.bincount: float64 sums straight from float32 rows
            iv = inv.numpy()

            def sums(X: Tensor) -> Tensor:
                Xn = X.numpy()
                return torch.from_numpy(np.stack([np.bincount(iv, weights=Xn[j], minlength=U) for j in range(3)], 1))
        else:

            def sums(X: Tensor) -> Tensor:
                return torch.zeros(U, 3, dtype=torch.float64, device=self.device).index_add_(0, inv, X.T.to(torch.float64))

        s = sums(P3)
        if C3 is not None:
            cs = sums(C3)
            cc = cnt.clone()
        else:
            cs = torch.zeros_like(s)
            cc = torch.zeros_like(cnt)
        self._merge(uk, cnt, s, cs, cc)

    def _merge(self, uk: Tensor, cnt: Tensor, s: Tensor, cs: Tensor, cc: Tensor) -> None:
        """Merge sorted unique keys with their sums into the map (vectorised)."""
        n_old = self._keys.shape[0]
        if n_old:
            pos = torch.searchsorted(self._keys, uk)
            posc = pos.clamp(max=n_old - 1)
            found = self._keys[posc] == uk
        else:
            found = torch.zeros_like(uk, dtype=torch.bool)
            posc = torch.zeros_like(uk)
        fidx = torch.nonzero(found).flatten()
        if fidx.numel():
            i = posc.index_select(0, fidx)
            self._count.index_add_(0, i, cnt.index_select(0, fidx))
            self._sum.index_add_(0, i, s.index_select(0, fidx))
            self._csum.index_add_(0, i, cs.index_select(0, fidx))
            self._ccount.index_add_(0, i, cc.index_select(0, fidx))
            self._miss.index_fill_(0, i, 0)
            self._cent.index_copy_(0, i, (self._sum.index_select(0, i) / self._count.index_select(0, i)[:, None]).float())
        nidx = torch.nonzero(~found).flatten()
        if nidx.numel():
            # merge two sorted key lists without a full sort: final slots from searchsorted
            nk = uk.index_select(0, nidx)
            cnt, s, cs, cc = (x.index_select(0, nidx) for x in (cnt, s, cs, cc))
            m = nk.shape[0]
            dev = nk.device
            # the new keys' insertion points (from the lookup above) fix every final slot;
            # index_copy_ is ~2x faster than index_put_ here and needs one searchsorted only
            base = pos.index_select(0, nidx) if n_old else torch.zeros_like(nk)
            slot_new = base + torch.arange(m, device=dev)
            is_old = torch.ones(n_old + m, dtype=torch.bool, device=dev)
            is_old[slot_new] = False
            slot_old = torch.nonzero(is_old).flatten()

            def merged(old: Tensor, add: Tensor) -> Tensor:
                out = torch.empty((n_old + m,) + tuple(old.shape[1:]), dtype=old.dtype, device=dev)
                out.index_copy_(0, slot_old, old)
                out.index_copy_(0, slot_new, add)
                return out

            self._keys = merged(self._keys, nk)
            self._count = merged(self._count, cnt)
            self._sum = merged(self._sum, s)
            self._csum = merged(self._csum, cs)
            self._ccount = merged(self._ccount, cc)
            self._miss = merged(self._miss, torch.zeros_like(nk))
            self._born = merged(self._born, torch.full_like(nk, self.version))
            self._cent = merged(self._cent, (s / cnt[:, None]).float())
            self._slot = merged(self._slot, _slot_of(nk))

    # ------------------------------------------------------------------ carving (A4)
    def carve(self, depth: Tensor, K: Tensor, T_wc: Tensor, margin: float | None = None, miss_limit: int | None = None) -> int:
        """Dynamic update: remove voxels that a new depth image sees through.

        A voxel whose centroid projects into the image at a pixel with valid depth ``d`` (the
        smallest valid depth over a ``carve_window`` neighbourhood) and lies at camera depth
        ``z < d - carve_margin`` was passed by the ray: it gets a miss. A voxel with
        ``|z - d| <= carve_margin`` is confirmed (misses reset). Voxels with
        ``miss_limit`` misses are removed.

        Args:
            depth: ``(H, W)``, ``(1, H, W)`` or ``(1, 1, H, W)`` metres, ``0`` = invalid.
            K: ``(3, 3)`` or ``(1, 3, 3)`` intrinsics.
            T_wc: ``(4, 4)`` or ``(1, 4, 4)`` camera-to-world pose.
            margin: overrides ``carve_margin`` (metres) for this call.
            miss_limit: overrides ``miss_limit`` for this call.

        Returns:
            Number of voxels removed.
        """
        margin = self.carve_margin if margin is None else check_positive(margin, "margin", allow_zero=True)
        limit = self.miss_limit if miss_limit is None else check_int(miss_limit, "miss_limit", minimum=1)
        check_float(depth, "depth")
        if depth.dim() == 4 and depth.shape[:2] == (1, 1):
            depth = depth[0, 0]
        elif depth.dim() == 3 and depth.shape[0] == 1:
            depth = depth[0]
        if depth.dim() != 2:
            raise ValueError(f"depth must have shape (H, W), (1, H, W) or (1, 1, H, W), got {tuple(depth.shape)}")
        check_float(K, "K")
        if K.dim() == 3 and K.shape[0] == 1:
            K = K[0]
        check_shape(K, "K", (3, 3))
        if not torch.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError("K must be finite with positive focal lengths")
        T = _as_poses(T_wc, 1)[0]
        self.version += 1
        if self.num_voxels == 0:
            return 0
        H, W = depth.shape
        f32 = torch.float32
        d = depth.detach().to(self.device, f32)
        d = torch.where(torch.isfinite(d) & (d > 0), d, torch.zeros_like(d))
        if self.carve_window > 1:
            big = torch.where(d > 0, d, torch.full_like(d, float("inf")))
            dmin = _min_filter(big, self.carve_window)
            d = torch.where(d > 0, dmin, d)
        # project the cached float32 centroids: pixel (u, v) and depth z in one (V,3)x(3,3) product
        T = T.to(self.device, torch.float64)
        Kd = K.detach().to(self.device, torch.float64)
        M = Kd @ T[:3, :3].T  # rows: K R^T
        off = -(M @ T[:3, 3])
        sub = None
        cent = self._cent
        if self.carve_subsample > 1:  # round robin over a uniform (key-order) voxel subsample
            sub = torch.nonzero(self._slot % self.carve_subsample == self._carves % self.carve_subsample).flatten()
            cent = cent.index_select(0, sub)
        self._carves += 1
        uvz = torch.addmm(off.to(f32), cent, M.T.to(f32))  # (V, 3) = K R^T (p - t)
        z = uvz[:, 2]
        front = z > 1e-6
        zs = torch.where(front, z, torch.ones_like(z))
        u = torch.round(uvz[:, 0] / zs)
        v = torch.round(uvz[:, 1] / zs)
        inside = front & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        cand = torch.nonzero(inside).flatten()  # only voxels in the view frustum are tested
        if cand.numel() == 0:
            return 0
        if sub is not None:
            u, v, z = u.index_select(0, cand), v.index_select(0, cand), z.index_select(0, cand)
            cand, local = sub.index_select(0, cand), torch.arange(cand.numel(), device=self.device)
        else:
            local = cand
        pix = v.index_select(0, local).to(torch.int64) * W + u.index_select(0, local).to(torch.int64)
        meas = d.reshape(-1).index_select(0, pix)
        zc = z.index_select(0, local)
        seen = meas > 0
        miss = seen & (zc < meas - margin)
        hit = seen & ((zc - meas).abs() <= margin)
        m_old = self._miss.index_select(0, cand)
        m_new = torch.where(miss, m_old + 1, torch.where(hit, torch.zeros_like(m_old), m_old))
        self._miss.index_copy_(0, cand, m_new)
        dc = m_new >= limit
        n = int(dc.sum())
        if n:
            drop = torch.zeros(self.num_voxels, dtype=torch.bool, device=self.device)
            drop[cand[dc]] = True
            self._removed.append((self.version, self._keys[drop].clone()))
            keep = ~drop
            for name in _STATE:
                setattr(self, name, getattr(self, name)[keep])
        return n

    def remove_keys(self, keys: Tensor) -> int:
        """Remove voxels by packed key (operator edits / applying deltas). Returns how many."""
        check_tensor(keys, "keys")
        keys = keys.to(self.device, torch.int64).reshape(-1)
        self.version += 1
        if self.num_voxels == 0 or keys.numel() == 0:
            return 0
        drop = torch.isin(self._keys, keys)
        n = int(drop.sum())
        if n:
            self._removed.append((self.version, self._keys[drop].clone()))
            keep = ~drop
            for name in _STATE:
                setattr(self, name, getattr(self, name)[keep])
        return n

    # ------------------------------------------------------------------ queries
    def points(self) -> Tensor:
        """``(V, 3)`` voxel centroids in world metres (map ``dtype``), sorted by key."""
        if self.num_voxels == 0:
            return torch.zeros(0, 3, dtype=self.dtype, device=self.device)
        return (self._sum / self._count[:, None].to(torch.float64)).to(self.dtype)

    def colors(self) -> Tensor | None:
        """``(V, 3)`` mean RGB in ``[0, 1]`` per voxel, or ``None`` if no colour was ever given
        (voxels without colour are ``0.5`` grey)."""
        if self.num_voxels == 0 or not bool((self._ccount > 0).any()):
            return None
        cc = self._ccount[:, None].to(torch.float64)
        c = torch.where(cc > 0, self._csum / cc.clamp(min=1), torch.full_like(self._csum, 0.5))
        return c.to(self.dtype)

    def counts(self) -> Tensor:
        """``(V,)`` int64 number of points integrated per voxel."""
        return self._count.clone()

    def voxel_centers(self, keys: Tensor | None = None) -> Tensor:
        """Centres of the voxels ``keys`` (default: all) as ``(V, 3)`` world metres."""
        k = self._keys if keys is None else keys.to(self.device, torch.int64)
        return ((unpack_keys(k).to(torch.float64) + 0.5) * self.voxel).to(self.dtype)

    def occupied(self, points: Tensor) -> Tensor:
        """Collision query: is the voxel containing each point occupied?

        Args:
            points: ``(M, 3)`` world points, metres.

        Returns:
            ``(M,)`` bool (``False`` for non-finite points).
        """
        check_float(points, "points")
        check_shape(points, "points", (None, 3))
        M = points.shape[0]
        out = torch.zeros(M, dtype=torch.bool, device=points.device)
        if M == 0 or self.num_voxels == 0:
            return out
        p = points.detach().to(self.device, torch.float64)
        fin = torch.isfinite(p).all(-1)
        idx = torch.floor(p[fin] / self.voxel).to(torch.int64)
        inr = ((idx >= -_OFF) & (idx < _OFF)).all(-1)
        k = pack_keys(idx.clamp(-_OFF, _OFF - 1))
        pos = torch.searchsorted(self._keys, k).clamp(max=self.num_voxels - 1)
        hit = (self._keys[pos] == k) & inr
        res = torch.zeros(M, dtype=torch.bool, device=self.device)
        res[fin] = hit
        return res.to(points.device)

    # ------------------------------------------------------------------ deltas (A7)
    def delta_since(self, version: int) -> tuple[Tensor, Tensor]:
        """Voxel keys added and removed since ``version``.

        Returns:
            ``added (A,)`` int64 sorted keys present now and (re)created after ``version``;
            ``removed (R,)`` int64 sorted keys removed after ``version`` and absent now.
        """
        version = check_int(version, "version", minimum=0)
        added = self._keys[self._born > version]
        rem = [k for ver, k in self._removed if ver > version]
        if rem:
            r = torch.unique(torch.cat(rem))
            r = r[~torch.isin(r, self._keys)]
        else:
            r = torch.zeros(0, dtype=torch.int64, device=self.device)
        return added.clone(), r

    def colors_of(self, keys: Tensor) -> Tensor | None:
        """Mean colours ``(A, 3)`` of existing voxels ``keys`` (sorted subset), or ``None``."""
        col = self.colors()
        if col is None or keys.numel() == 0:
            return None
        pos = torch.searchsorted(self._keys, keys.to(self.device))
        return col[pos.clamp(max=self.num_voxels - 1)]

    def apply_delta(self, added: Tensor, removed: Tensor, colors: Tensor | None = None) -> None:
        """Operator side: insert voxels ``added`` (at their centres, count 1) and drop ``removed``.

        Existing voxels in ``added`` are left as they are (idempotent).
        """
        check_tensor(added, "added")
        check_tensor(removed, "removed")
        added = added.to(self.device, torch.int64).reshape(-1)
        removed = removed.to(self.device, torch.int64).reshape(-1)
        if removed.numel():
            self.remove_keys(removed)
        self.version += 1
        if added.numel() == 0:
            return
        uk, first = _unique_first(added)
        cen = (unpack_keys(uk).to(torch.float64) + 0.5) * self.voxel
        cnt = torch.ones_like(uk)
        if colors is not None:
            cs = colors.to(self.device, torch.float64).reshape(-1, 3)[first]
            cc = torch.ones_like(uk)
        else:
            cs = torch.zeros_like(cen)
            cc = torch.zeros_like(uk)
        if self.num_voxels:
            pos = torch.searchsorted(self._keys, uk).clamp(max=self.num_voxels - 1)
            new = self._keys[pos] != uk
            uk, cnt, cen, cs, cc = uk[new], cnt[new], cen[new], cs[new], cc[new]
        self._merge(uk, cnt, cen, cs, cc)

    # ------------------------------------------------------------------ export
    def to_open3d(self):
        """The map as an ``open3d.geometry.PointCloud`` (float64)."""
        import open3d as o3d

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points().double().cpu().numpy()))
        col = self.colors()
        if col is not None:
            pc.colors = o3d.utility.Vector3dVector(col.double().clamp(0, 1).cpu().numpy())
        return pc

    def export_ply(self, path: str | pathlib.Path) -> pathlib.Path:
        """Write the voxel centroids (and colours) as a PLY point cloud via Open3D."""
        import open3d as o3d

        path = pathlib.Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if not o3d.io.write_point_cloud(str(path), self.to_open3d(), write_ascii=False):
            raise OSError(f"path: could not write {path}")
        return path


def _pack_rows(P3: Tensor, voxel: float) -> Tensor:
    """Packed keys ``(M,)`` of points given as rows ``(3, M)`` (any float dtype)."""
    if P3.shape[1]:
        lo, hi = torch.aminmax(P3)
        if float(lo) < -_OFF * voxel or float(hi) >= (_OFF - 1) * voxel:
            raise ValueError(f"points: voxel indices must lie in [-{_OFF}, {_OFF}) (point too far from the origin)")
    q = torch.floor(P3 * (1.0 / voxel)).to(torch.int64) + _OFF
    return (q[0] << (2 * _BITS)) | (q[1] << _BITS) | q[2]


def _min_filter(img: Tensor, w: int) -> Tensor:
    """Minimum over ``w x w`` windows of ``(H, W)`` float32 (OpenCV erosion on CPU, ~30x faster
    than ``max_pool2d`` there; pooling elsewhere). Outside the image counts as ``+inf``."""
    if img.device.type == "cpu":
        import cv2

        out = cv2.erode(img.contiguous().numpy(), np.ones((w, w), np.uint8), borderType=cv2.BORDER_CONSTANT,
                        borderValue=float("inf"))
        return torch.from_numpy(out)
    return -F.max_pool2d(-img[None, None], w, stride=1, padding=w // 2)[0, 0]


def _group(keys: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Sorted unique keys, inverse indices and counts. On CPU ``np.unique`` (about 2x faster
    than ``torch.unique(return_inverse=True)`` for 10^4-10^6 int64 keys, measured in
    ``benchmarks/bench_maps.py``); ``torch.unique`` on other devices."""
    if keys.device.type == "cpu":
        uk, inv, cnt = np.unique(keys.numpy(), return_inverse=True, return_counts=True)
        return (torch.from_numpy(uk), torch.from_numpy(np.ascontiguousarray(inv.reshape(-1), dtype=np.int64)),
                torch.from_numpy(cnt.astype(np.int64, copy=False)))
    return torch.unique(keys, sorted=True, return_inverse=True, return_counts=True)


def _unique_first(x: Tensor) -> tuple[Tensor, Tensor]:
    """Sorted unique values of ``x`` and the index of one occurrence of each."""
    uk, inv = torch.unique(x, sorted=True, return_inverse=True)
    first = torch.full((uk.shape[0],), x.shape[0], dtype=torch.int64, device=x.device)
    first = first.scatter_reduce(0, inv, torch.arange(x.shape[0], device=x.device), reduce="amin")
    return uk, first


def check_points(points: Tensor) -> Tensor:
    from .._checks import check_points as cp

    return cp(points)


def _as_poses(T_wc: Any, B: int) -> Tensor:
    check_float(T_wc, "T_wc")
    if T_wc.dim() == 2:
        check_shape(T_wc, "T_wc", (4, 4))
        T_wc = T_wc[None].expand(B, 4, 4)
    check_shape(T_wc, "T_wc", (None, 4, 4))
    if T_wc.shape[0] != B:
        raise ValueError(f"T_wc has batch size {T_wc.shape[0]} but the input has {B}")
    if not torch.isfinite(T_wc).all():
        raise ValueError("T_wc must be finite")
    return T_wc.detach().to(torch.float64)
