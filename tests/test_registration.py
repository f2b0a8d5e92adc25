"""Tests of env3d_torch.registration: rigid fit, ICP, FRIR, register(), odometry."""
from __future__ import annotations


import pytest
import torch

from env3d_torch import Frames
from env3d_torch.registration import (RegistrationResult, icp_register, information_points, odometry,
                                      register, rigid_fit, se3_exp)

# ----------------------------------------------------------------------------- analytic scene


def box_room_depth(T_wc: torch.Tensor, H: int = 120, W: int = 160, f: float = 130.0, box: bool = True,
                   wall_only: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact depth of a box room (x in [-1.6, 1.4], y in [-1.1, 0.9], z in [-0.8, 2.5]) with two
    boxes inside, seen by cameras ``T_wc (B,4,4)`` (float64). Returns depth (B,1,H,W), K (B,3,3)."""
    T_wc = T_wc.double()
    B = T_wc.shape[0]
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]], dtype=torch.float64).expand(B, 3, 3)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    rc = torch.stack([(u - K[0, 0, 2]) / f, (v - K[0, 1, 2]) / f, torch.ones_like(u)], -1)  # (H,W,3), z = 1
    R, o = T_wc[:, :3, :3], T_wc[:, :3, 3]
    d = torch.einsum("bij,hwj->bhwi", R, rc)  # world ray per pixel (not unit; t is camera z)
    o = o[:, None, None, :].expand_as(d)
    t = torch.full(d.shape[:-1], float("inf"), dtype=torch.float64)
    if wall_only:
        with torch.no_grad():
            tz = (2.0 - o[..., 2]) / d[..., 2]
            t = torch.where(tz > 0, tz, t)
        return t.where(torch.isfinite(t), torch.zeros_like(t))[:, None].float(), K.float()
    lo = torch.tensor([-1.6, -1.1, -0.8], dtype=torch.float64)
    hi = torch.tensor([1.4, 0.9, 2.5], dtype=torch.float64)
    # inside the room: nearest positive exit through the six walls
    with torch.no_grad():
        tl = (lo - o) / d
        th = (hi - o) / d
        tt = torch.where(d > 0, th, tl)
        t = torch.minimum(t, torch.where(tt > 0, tt, torch.full_like(tt, float("inf"))).amin(-1))
        if box:
            for blo, bhi in (((-0.5, 0.2, 1.2), (0.1, 0.9, 1.6)), ((0.4, -0.3, 1.7), (0.9, 0.3, 2.0))):
                blo = torch.tensor(blo, dtype=torch.float64)
                bhi = torch.tensor(bhi, dtype=torch.float64)
                t1 = (blo - o) / d
                t2 = (bhi - o) / d
                tn = torch.minimum(t1, t2).amax(-1)
                tf = torch.maximum(t1, t2).amin(-1)
                hit = (tn <= tf) & (tn > 0)
                t = torch.where(hit & (tn < t), tn, t)
    z = torch.where(torch.isfinite(t), t, torch.zeros_like(t))
    return z[:, None].float(), K.float()


def pose(rx=0.0, ry=0.0, rz=0.0, tx=0.0, ty=0.0, tz=0.0, dtype=torch.float64) -> torch.Tensor:
    xi = torch.tensor([[rx, ry, rz, tx, ty, tz]], dtype=dtype)
    return se3_exp(xi)[0]


def pair(T_ab: torch.Tensor, H=120, W=160, f=130.0, base=None, **kw):
    """Frames a (at base pose) and b (at base @ T_ab): T_ab maps b's points into a."""
    base = pose(0.05, -0.1, 0.02, 0.1, -0.05, 0.0) if base is None else base
    Ta = base[None]
    Tb = (base @ T_ab)[None]
    za, K = box_room_depth(Ta, H, W, f, **kw)
    zb, _ = box_room_depth(Tb, H, W, f, **kw)
    return Frames.from_depth(za, K), Frames.from_depth(zb, K)


def rot_err_deg(T1: torch.Tensor, T2: torch.Tensor) -> torch.Tensor:
    """Precise small rotation angle between (B,4,4) transforms (degrees)."""
    R = T1[:, :3, :3].double().transpose(1, 2) @ T2[:, :3, :3].double()
    w = torch.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1) / 2
    return torch.rad2deg(torch.asin(w.norm(dim=-1).clamp(max=1)))


def trans_err(T1: torch.Tensor, T2: torch.Tensor) -> torch.Tensor:
    return (T1[:, :3, 3].double() - T2[:, :3, 3].double()).norm(dim=-1)


def random_T(B: int, g: torch.Generator, rot=0.3, tr=0.2) -> torch.Tensor:
    xi = torch.cat([(torch.rand(B, 3, generator=g, dtype=torch.float64) - 0.5) * 2 * rot,
                    (torch.rand(B, 3, generator=g, dtype=torch.float64) - 0.5) * 2 * tr], 1)
    return se3_exp(xi)


# ----------------------------------------------------------------------------- rigid fit


def test_rigid_fit_exact_batched():
    g = torch.Generator().manual_seed(0)
    T = random_T(4, g)
    b = torch.rand(4, 50, 3, generator=g, dtype=torch.float64)
    a = b @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
    Te = rigid_fit(a, b)
    assert Te.shape == (4, 4, 4) and Te.dtype == torch.float64
    assert torch.allclose(Te, T, atol=1e-10)
    # float32 too, and weights / mask ignore outliers
    a2 = a.clone()
    a2[:, :5] += 1.0
    m = torch.ones(4, 50, dtype=torch.bool)
    m[:, :5] = False
    assert torch.allclose(rigid_fit(a2, b, mask=m), T, atol=1e-9)
    w = m.double()
    assert torch.allclose(rigid_fit(a2, b, weights=w), T, atol=1e-9)
    assert torch.allclose(rigid_fit(a.float(), b.float()).double(), T, atol=1e-4)


def test_rigid_fit_reflection_guard_and_degenerate():
    g = torch.Generator().manual_seed(1)
    b = torch.rand(1, 30, 3, generator=g, dtype=torch.float64)
    a = b * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)  # a mirror image: best proper rotation
    T = rigid_fit(a, b)
    assert torch.allclose(torch.linalg.det(T[:, :3, :3]), torch.ones(1, dtype=torch.float64))
    z = rigid_fit(a, b, weights=torch.zeros(1, 30, dtype=torch.float64))
    assert torch.equal(z, torch.eye(4, dtype=torch.float64)[None])
    e = rigid_fit(torch.zeros(2, 0, 3), torch.zeros(2, 0, 3))
    assert torch.equal(e, torch.eye(4).expand(2, 4, 4)) and torch.isfinite(e).all()


def test_rigid_fit_gradcheck():
    g = torch.Generator().manual_seed(2)
    b = torch.rand(2, 6, 3, generator=g, dtype=torch.float64)
    T = random_T(2, g)
    a = (b @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3] + 0.01 * torch.randn(2, 6, 3, generator=g, dtype=torch.float64))
    w = torch.rand(2, 6, generator=g, dtype=torch.float64) + 0.5
    a.requires_grad_(True)
    b.requires_grad_(True)
    w.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b, w: rigid_fit(a, b, weights=w), (a, b, w), eps=1e-6, atol=1e-5)


def test_rigid_fit_bad_input():
    with pytest.raises(TypeError, match="a"):
        rigid_fit([[0, 0, 0]], torch.zeros(1, 1, 3))
    with pytest.raises(ValueError, match="b"):
        rigid_fit(torch.zeros(1, 4, 3), torch.zeros(1, 5, 3))
    with pytest.raises(ValueError, match="weights"):
        rigid_fit(torch.zeros(1, 4, 3), torch.zeros(1, 4, 3), weights=torch.zeros(1, 3))
    with pytest.raises(ValueError, match="weights"):
        rigid_fit(torch.zeros(1, 4, 3), torch.zeros(1, 4, 3), weights=-torch.ones(1, 4))
    with pytest.raises(TypeError, match="mask"):
        rigid_fit(torch.zeros(1, 4, 3), torch.zeros(1, 4, 3), mask=torch.ones(1, 4))


# ----------------------------------------------------------------------------- ICP

ICP_EXACT = dict(finest_level=0, n_levels=3, iterations=(8, 8, 10))
# the former default (configs/registration/icp_subsample.yaml): strided finest level, no crease gate
ICP_SUBSAMPLE = dict(pyramid_first="subsample", curv_th=None, iterations=(3, 4, 6), degenerate_th=1e-3)


@pytest.mark.parametrize("T_true", [pose(0.01, -0.02, 0.005, 0.01, -0.005, 0.008), pose(-0.03, 0.01, 0.0, 0.0, 0.02, -0.01)])
def test_icp_recovers_known_transform(T_true):
    fa, fb = pair(T_true, H=240, W=320, f=260.0)
    r = register(fa, fb, method="icp", **ICP_EXACT)
    assert isinstance(r, RegistrationResult)
    assert r.T_ab.shape == (1, 4, 4) and r.T_ab.dtype == torch.float32
    assert rot_err_deg(r.T_ab, T_true[None]).item() < 0.05
    assert trans_err(r.T_ab, T_true[None]).item() < 5e-4
    assert not r.degenerate.item() and r.converged.item()
    assert r.n_corr.item() > 10000 and r.rmse.item() < 2e-3


def test_icp_default_settings_and_float64():
    T_true = pose(0.02, 0.01, -0.01, 0.005, 0.01, 0.0)
    fa, fb = pair(T_true, H=240, W=320, f=260.0)
    r = register(fa, fb)  # defaults (finest level 160x120 here: min_level_width)
    assert rot_err_deg(r.T_ab, T_true[None]).item() < 0.2
    assert trans_err(r.T_ab, T_true[None]).item() < 5e-3
    fa64 = Frames.from_depth(fa.depth.double(), fa.K.double())
    fb64 = Frames.from_depth(fb.depth.double(), fb.K.double())
    r64 = register(fa64, fb64, **ICP_EXACT)
    assert r64.T_ab.dtype == torch.float64
    assert rot_err_deg(r64.T_ab, T_true[None]).item() < 0.05 and trans_err(r64.T_ab, T_true[None]).item() < 5e-4


def _sequence(n=4, H=120, W=160, f=130.0):
    steps = [pose(0.01, -0.008 * (k % 2), 0.004, 0.006, -0.003 * k, 0.004) for k in range(1, n)]
    T = [pose(0.05, -0.1, 0.02, 0.1, -0.05, 0.0)]
    for s in steps:
        T.append(T[-1] @ s)
    T = torch.stack(T)
    z, K = box_room_depth(T, H, W, f)
    return Frames.from_depth(z, K), T


@pytest.mark.parametrize("method", ["icp", "frir"])
def test_batch_equals_one_by_one(method):
    fr, _ = _sequence(4)
    kw = ICP_EXACT if method == "icp" else dict(v_max_t=1.0, v_max_r=1.0)
    a = Frames.from_depth(fr.depth[:-1], fr.K[:-1])
    b = Frames.from_depth(fr.depth[1:], fr.K[1:])
    rb = register(a, b, method=method, **kw)  # consecutive: shared pyramid path for ICP
    # a shuffled (non-consecutive) batch takes the unshared path
    perm = torch.tensor([2, 0, 1])
    rp = register(Frames.from_depth(a.depth[perm], a.K[perm]), Frames.from_depth(b.depth[perm], b.K[perm]), method=method, **kw)
    for k in range(3):
        r1 = register(Frames.from_depth(a.depth[k:k + 1], a.K[k:k + 1]), Frames.from_depth(b.depth[k:k + 1], b.K[k:k + 1]),
                      method=method, **kw)
        assert torch.allclose(rb.T_ab[k], r1.T_ab[0], atol=1e-5)
        assert torch.allclose(rp.T_ab[(perm == k).nonzero()[0, 0]], r1.T_ab[0], atol=1e-5)
        assert rb.n_corr[k] == r1.n_corr[0] and rb.degenerate[k] == r1.degenerate[0]


def test_default_icp_batch_equals_one_by_one_block_level():
    """The default (block-mean finest level, here 160x120 from 320x240) over a consecutive batch
    (block level made once per frame) and a shuffled one equals pair-by-pair registration."""
    fr, _ = _sequence(4, H=240, W=320, f=260.0)
    a = Frames.from_depth(fr.depth[:-1], fr.K[:-1])
    b = Frames.from_depth(fr.depth[1:], fr.K[1:])
    rb = register(a, b)
    perm = torch.tensor([1, 2, 0])
    rp = register(Frames.from_depth(a.depth[perm], a.K[perm]), Frames.from_depth(b.depth[perm], b.K[perm]))
    for k in range(3):
        r1 = register(Frames.from_depth(a.depth[k:k + 1], a.K[k:k + 1]), Frames.from_depth(b.depth[k:k + 1], b.K[k:k + 1]))
        assert torch.allclose(rb.T_ab[k], r1.T_ab[0], atol=1e-5)
        assert torch.allclose(rp.T_ab[(perm == k).nonzero()[0, 0]], r1.T_ab[0], atol=1e-5)
        assert rb.n_corr[k] == r1.n_corr[0] and not rb.degenerate[k]


@pytest.mark.parametrize("method", ["icp", "frir", "frir+icp"])
def test_standstill_is_identity(method):
    fa, _ = pair(pose())
    r = register(fa, fa, method=method)
    assert torch.allclose(r.T_ab, torch.eye(4)[None], atol=1e-6)
    assert torch.isfinite(r.rmse).all()


@pytest.mark.parametrize("method", ["icp", "frir"])
def test_featureless_wall_is_degenerate(method):
    fa, fb = pair(pose(0.0, 0.01, 0.0, 0.02, 0.0, 0.0), wall_only=True)
    init = pose(0.0, 0.0, 0.0, 0.001, 0.0, 0.0, dtype=torch.float32)[None]
    r = register(fa, fb, method=method, init=init)
    assert r.degenerate.item()
    assert torch.allclose(r.T_ab, init)
    r0 = register(fa, fb, method=method)
    assert r0.degenerate.item() and torch.allclose(r0.T_ab, torch.eye(4)[None])


@pytest.mark.parametrize("method", ["icp", "frir", "frir+icp"])
def test_all_invalid_frames(method):
    K = torch.tensor([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]]).expand(2, 3, 3)
    fa = Frames.from_depth(torch.zeros(2, 1, 60, 80), K)
    fb = Frames.from_depth(torch.zeros(2, 1, 60, 80), K)
    r = register(fa, fb, method=method)
    assert torch.equal(r.T_ab, torch.eye(4).expand(2, 4, 4))
    assert r.degenerate.all() and not r.converged.any()
    assert torch.isfinite(r.rmse).all() and (r.n_corr == 0).all()


def test_icp_gradient_flows_to_depth():
    T_true = pose(0.01, 0.0, 0.0, 0.0, 0.005, 0.0)
    fa, fb = pair(T_true, H=60, W=80, f=65.0)
    da = fa.depth.double().requires_grad_(True)
    r = icp_register(da, fb.depth.double(), fa.K.double(), finest_level=0, n_levels=2, iterations=(3, 3))
    r.T_ab[:, :3, 3].sum().backward()
    assert da.grad is not None and torch.isfinite(da.grad).all() and da.grad.abs().sum() > 0


def test_icp_gradient_flows_to_depth_through_block_level():
    T_true = pose(0.01, 0.0, 0.0, 0.0, 0.005, 0.0)
    fa, fb = pair(T_true, H=120, W=160, f=130.0)
    db = fb.depth.double().requires_grad_(True)
    r = icp_register(fa.depth.double(), db, fa.K.double(), finest_level=1, n_levels=2, iterations=(2, 2), pyramid_first="block")
    r.T_ab[:, :3, 3].sum().backward()
    assert db.grad is not None and torch.isfinite(db.grad).all() and db.grad.abs().sum() > 0


def test_depth_pyramid_block_level():
    from env3d_torch.registration.icp import depth_pyramid

    g = torch.Generator().manual_seed(0)
    z = 1.0 + 0.5 * torch.rand(2, 1, 48, 64, generator=g, dtype=torch.float64)  # smooth enough: no jumps
    K = torch.tensor([[60.0, 0, 31.5], [0, 61.0, 23.5], [0, 0, 1]], dtype=torch.float64).expand(2, 3, 3)
    blk = depth_pyramid(z, K, 2, 2, jump_th=0.5, first="block")
    ref = depth_pyramid(z, K, 2, 2, jump_th=0.5, first="mean")  # repeated 2x2 means: same 4x4 block centres
    assert [d.shape for d, _ in blk] == [(2, 1, 12, 16), (2, 1, 6, 8)]
    for (d1, K1), (d2, K2) in zip(blk, ref):
        assert torch.allclose(d1, d2, atol=1e-12) and torch.allclose(K1, K2)
    # invalid pixels are left out of the mean; a block across a depth step keeps its pixel (1, 1);
    # an empty block stays 0
    z = torch.full((1, 1, 8, 8), 2.0, dtype=torch.float64)
    z[0, 0, 0, :2] = 0.0
    z[0, 0, 4:, 4:] = 0.0
    z[0, 0, 0:4, 4:6] = 3.0
    d = depth_pyramid(z, K[:1], 1, 2, jump_th=0.05, first="block")[0][0][0, 0]
    assert torch.equal(d, torch.tensor([[2.0, 3.0], [2.0, 0.0]], dtype=torch.float64))
    with pytest.raises(ValueError, match="first"):
        depth_pyramid(z, K[:1], 1, 2, first="median")


def _kinect_noise(z: torch.Tensor, seed: int) -> torch.Tensor:
    """Structured-light depth noise sigma = 1.425e-3 z^2 m, rounded to 1/5000 m (TUM units)."""
    g = torch.Generator().manual_seed(seed)
    n = z + 1.425e-3 * z * z * torch.randn(z.shape, generator=g)
    return torch.where(z > 0, torch.round(n * 5000) / 5000, torch.zeros_like(z))


def test_icp_noisy_standstill_below_noise():
    """Issue #4 target: standstill error < 0.3 mm per pair with independent sensor noise in both
    frames (640x480). The default block-mean finest level averages the noise; single-pixel
    subsampling (configs/registration/icp_subsample.yaml) is several times worse."""
    z, K = box_room_depth(pose(0.05, -0.1, 0.02, 0.1, -0.05, 0.0)[None], 480, 640, 520.0)
    za = torch.cat([_kinect_noise(z, 0), _kinect_noise(z, 2)])
    zb = torch.cat([_kinect_noise(z, 1), _kinect_noise(z, 3)])
    fa, fb = Frames.from_depth(za, K.expand(2, 3, 3)), Frames.from_depth(zb, K.expand(2, 3, 3))
    r = register(fa, fb)
    e = trans_err(r.T_ab, torch.eye(4).expand(2, 4, 4))
    assert (e < 3e-4).all() and (rot_err_deg(r.T_ab, torch.eye(4).expand(2, 4, 4)) < 0.02).all()
    e_sub = trans_err(register(fa, fb, **ICP_SUBSAMPLE).T_ab, torch.eye(4).expand(2, 4, 4))
    assert e.mean() < 0.5 * e_sub.mean()


def test_min_level_width_small_images_full_resolution():
    """The finest level is not coarsened below ``min_level_width`` pixels: a 160-wide pair runs at
    full resolution by default (same result as ``finest_level=0``), 0 turns the bound off."""
    T_true = pose(0.01, -0.01, 0.0, 0.004, 0.0, 0.002)
    fa, fb = pair(T_true)  # 120x160
    r = register(fa, fb)
    r0 = register(fa, fb, finest_level=0)
    assert torch.equal(r.T_ab, r0.T_ab)
    r2 = register(fa, fb, min_level_width=0)  # 40x30 finest level
    assert not torch.equal(r.T_ab, r2.T_ab)
    assert trans_err(r.T_ab, T_true[None]).item() < 5e-4 and rot_err_deg(r.T_ab, T_true[None]).item() < 0.05


def test_init_and_pose_guess():
    T_true = pose(0.02, -0.01, 0.0, 0.01, 0.0, 0.0)
    base = pose(0.05, -0.1, 0.02, 0.1, -0.05, 0.0)
    fa, fb = pair(T_true, base=base)
    fa.pose_guess = base[None].float()
    fb.pose_guess = (base @ T_true)[None].float()
    r = register(fa, fb, method="icp", iterations=(0, 0, 0))  # no iterations: result is the pose guess
    assert torch.allclose(r.T_ab, T_true[None].float(), atol=1e-5)
    r2 = register(fa, fb, method="icp", init=torch.eye(4), iterations=(0, 0, 0))
    assert torch.allclose(r2.T_ab, torch.eye(4)[None])


# ----------------------------------------------------------------------------- FRIR


def test_information_points():
    T_true = pose(0.0, 0.02, 0.0, 0.01, 0.0, 0.0)
    fa, fb = pair(T_true)
    ia, ib, pa, pb = information_points(fa.depth, fb.depth, fa.K)
    assert ia.shape == ib.shape and pa.shape == (1, ia.shape[1], 3)
    na, nb = (ia >= 0).sum().item(), (ib >= 0).sum().item()
    assert na > 20 and nb > 20
    # points are unprojected pixels of their own frame, on the near side of a depth jump
    za = fa.depth.reshape(-1)[ia[ia >= 0]]
    assert torch.allclose(pa[ia >= 0][:, 2], za)
    assert torch.all(pa[ia < 0] == 0)
    e0 = information_points(fa.depth, fa.depth, fa.K)[0]
    assert (e0 >= 0).sum() == 0  # standstill: empty differential image


def test_edge_weight_box_count_exact():
    """(6.11) edge weights are exact integer window counts (zeros outside the image), also at the
    w_max = 17 boundary where a float box filter can round 17 down."""
    from env3d_torch.registration.frir import _box_count

    g = torch.Generator().manual_seed(0)
    m = torch.rand(2, 13, 17, generator=g) < 0.6
    for r in (1, 2, 3):
        k = 2 * r + 1
        pad = torch.nn.functional.pad(m.to(torch.int64), (r, r, r, r))
        ref = sum(pad[:, i:i + 13, j:j + 17] for i in range(k) for j in range(k))
        assert torch.equal(_box_count(m, r).to(torch.int64), ref)
    # (6.12) on counts: fractional bounds select the same integer range
    fa, fb = pair(pose(0.0, 0.02, 0.0, 0.01, 0.0, 0.0))
    for (a1, b1), (a2, b2) in ((((1, 17), (1.5, 16.5))), (((-1, 26), (-3, 30))), (((3, 10), (3.2, 9.7)))):
        r1 = information_points(fa.depth, fb.depth, fa.K, w_min=a1, w_max=b1)
        r2 = information_points(fa.depth, fb.depth, fa.K, w_min=a2, w_max=b2)
        assert all(torch.equal(x, y) for x, y in zip(r1, r2))
    assert (information_points(fa.depth, fb.depth, fa.K, w_min=5, w_max=6)[0] >= 0).sum() == 0  # empty range


def test_frir_reduces_error_on_box_room():
    T_true = pose(0.01, -0.015, 0.005, 0.008, -0.004, 0.006)
    fa, fb = pair(T_true, H=240, W=320, f=260.0)
    r = register(fa, fb, method="frir", v_max_t=1.0, v_max_r=1.0)
    assert not r.degenerate.item() and r.n_info.item() > 100 and r.iterations.item() >= 1
    eye = torch.eye(4)[None]
    assert rot_err_deg(r.T_ab, T_true[None]) < 0.5 * rot_err_deg(eye, T_true[None])
    rc = register(fa, fb, method="frir+icp", frir=dict(v_max_t=1.0, v_max_r=1.0), icp=ICP_EXACT)
    assert rot_err_deg(rc.T_ab, T_true[None]).item() < 0.05 and trans_err(rc.T_ab, T_true[None]).item() < 5e-4


# ----------------------------------------------------------------------------- register() errors, odometry


def test_register_bad_input():
    fa, fb = pair(pose())
    with pytest.raises(TypeError, match="frames_a"):
        register(fa.depth, fb)
    with pytest.raises(TypeError, match="frames_b"):
        register(fa, None)
    two = Frames.from_depth(fa.depth.expand(2, -1, -1, -1), fa.K.expand(2, 3, 3))
    with pytest.raises(ValueError, match="batch size"):
        register(two, fb)
    with pytest.raises(ValueError, match="image size"):
        register(fa, Frames.from_depth(fb.depth[..., :60, :80], fb.K))
    with pytest.raises(ValueError, match="intrinsics"):
        register(fa, Frames.from_depth(fb.depth, fb.K * torch.tensor([[1.1, 1, 1], [1, 1.1, 1], [1, 1, 1]])))
    with pytest.raises(ValueError, match="method"):
        register(fa, fb, method="gicp")
    with pytest.raises(ValueError, match="init"):
        register(fa, fb, init=torch.eye(3))
    with pytest.raises(TypeError, match="init"):
        register(fa, fb, init=[[1, 0], [0, 1]])
    with pytest.raises(ValueError, match="threads"):
        register(fa, fb, threads=0)
    with pytest.raises(ValueError, match="iterations"):
        register(fa, fb, iterations=(1, 2))
    with pytest.raises(ValueError, match="first"):
        register(fa, fb, pyramid_first="median")
    with pytest.raises(ValueError, match="alpha_th"):
        register(fa, fb, alpha_th=95.0)


def test_odometry_chains_poses(tmp_path):
    fr, T = _sequence(5)
    T_wc, res = odometry(fr, batch_size=2, **ICP_EXACT)
    assert T_wc.shape == (5, 4, 4) and T_wc.dtype == torch.float64 and len(res) == 4
    assert torch.equal(T_wc[0], torch.eye(4, dtype=torch.float64))
    T_rel_gt = torch.linalg.inv(T[0]) @ T  # poses relative to the first frame
    assert rot_err_deg(T_wc, T_rel_gt).max() < 0.1 and trans_err(T_wc, T_rel_gt).max() < 2.5e-3
    one, r1 = odometry(Frames.from_depth(fr.depth[:1], fr.K[:1]))
    assert one.shape == (1, 4, 4) and len(r1) == 0
    from env3d_torch.registration import write_trajectory

    p = write_trajectory(tmp_path / "t.txt", torch.arange(5, dtype=torch.float64), T_wc)
    assert len([l for l in p.read_text().splitlines() if not l.startswith("#")]) == 5
    with pytest.raises(TypeError, match="frames_or_sequence"):
        odometry(42)
    with pytest.raises(ValueError, match="batch_size"):
        odometry(fr, batch_size=0)
