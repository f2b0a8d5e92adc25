"""Tests for env3d_torch.filters (SPEC 4.3): exact synthetic ground truth, batching, errors."""
from __future__ import annotations

import inspect
import math
import pathlib
import warnings

import numpy as np
import pytest
import torch

from env3d_torch import Frames
from env3d_torch.filters import (
    CASCADES,
    DepthFilter,
    amplitude_filter,
    filter_depth,
    jump_edge_angle,
    jump_edge_filter,
    mean_neighbor_distance,
    passthrough_filter,
    speckle_filter,
    speckle_labels,
    statistical_outlier_filter,
)

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _K(B: int, H: int, W: int, f: float = 60.0, dtype=torch.float32) -> torch.Tensor:
    K = torch.tensor([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    return K.expand(B, 3, 3).clone()


def _wall(B=1, H=48, W=64, z=2.0, dtype=torch.float32):
    return torch.full((B, 1, H, W), z, dtype=dtype)


def _speckle_scene(B=1, H=48, W=64):
    """Wall at 2 m with blobs of known size 0.5 m in front (speckles) and one big blob."""
    d = _wall(B, H, W)
    gt = torch.zeros_like(d, dtype=torch.bool)
    blobs = [(2, 2, 1, 1), (5, 10, 1, 3), (10, 20, 2, 5), (20, 5, 4, 5), (30, 40, 3, 7)]  # y, x, h, w
    for y, x, h, w in blobs:
        d[:, :, y:y + h, x:x + w] = 1.5
        gt[:, :, y:y + h, x:x + w] = True
    d[:, :, 36:44, 50:60] = 1.4  # 80 px foreground object: kept
    d[:, :, 40, 10] = 2.1  # 10 cm bump: joined to the wall, kept
    return d, gt


def _jump_scene(H=40, W=48):
    """Foreground square at 1 m in front of a wall at 2 m, with a ring of flying pixels (1.5 m)."""
    d = _wall(1, H, W)
    y0, y1, x0, x1 = 12, 28, 14, 34
    d[:, :, y0:y1, x0:x1] = 1.0
    fly = torch.zeros_like(d, dtype=torch.bool)
    fly[:, :, y0 - 1:y1 + 1, x0 - 1:x1 + 1] = True
    fly[:, :, y0:y1, x0:x1] = False
    d[fly] = 1.5
    # pixels at Chebyshev distance >= 2 from the flying ring are "interior" (never near an edge)
    near = torch.nn.functional.max_pool2d(fly.float(), 5, stride=1, padding=2) > 0
    return d, fly, ~near


# ----------------------------------------------------------------------------- passthrough
def test_passthrough_exact():
    d = torch.tensor([0.0, 0.3, 1.0, 4.99, 5.0, 5.01, 9.0]).view(1, 1, 1, 7)
    fd, rm = passthrough_filter(d, z_min=0.5, z_max=5.0)
    assert rm.tolist() == [[[[False, True, False, False, False, True, True]]]]
    assert torch.equal(fd, torch.where(rm, torch.zeros_like(d), d))
    fd, rm = passthrough_filter(d)
    assert rm.sum() == 2 and fd.max() == 5.0


# ----------------------------------------------------------------------------- amplitude
def test_amplitude_exact():
    g = torch.Generator().manual_seed(0)
    d = 1 + torch.rand(2, 1, 8, 9, generator=g)
    d[0, 0, 0, 0] = 0.0
    a = torch.rand(2, 1, 8, 9, generator=g) * 0.1
    a[1, 0, 3, 3] = 0.03  # exactly at the threshold: kept (6.2 removes A < A_th)
    fd, rm = amplitude_filter(d, a, a_th=0.03)
    assert torch.equal(rm, (d > 0) & (a < 0.03))
    assert not rm[1, 0, 3, 3]
    assert torch.equal(fd, torch.where(rm, torch.zeros_like(d), d))


def test_amplitude_missing_raises():
    with pytest.raises(ValueError, match="amplitude"):
        amplitude_filter(_wall(), None)
    with pytest.raises(ValueError, match="amplitude"):
        amplitude_filter(_wall(1, 4, 4), torch.ones(1, 1, 4, 5))
    with pytest.raises(TypeError, match="amplitude"):
        amplitude_filter(_wall(1, 4, 4), torch.ones(1, 1, 4, 4, dtype=torch.int32))


# ----------------------------------------------------------------------------- jump edge
def test_jump_edge_angle_matches_eq_6_3():
    """xi from the library equals pi - min_k arcsin(||q_k|| / ||q_k - p|| * sin(phi_k))."""
    g = torch.Generator().manual_seed(1)
    H, W = 7, 8
    d = (1.0 + 2.0 * torch.rand(1, 1, H, W, generator=g)).double()
    K = _K(1, H, W, f=50.0, dtype=torch.float64)
    xi = jump_edge_angle(d, K)[0, 0].numpy()
    fx, fy, cx, cy = 50.0, 50.0, (W - 1) / 2, (H - 1) / 2
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones((H, W))], -1)
    P = d[0, 0].numpy()[..., None] * rays
    for i in range(H):
        for j in range(W):
            best = math.inf
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    if (di or dj) and 0 <= i + di < H and 0 <= j + dj < W:
                        p, q = P[i, j], P[i + di, j + dj]
                        r1, r2 = rays[i, j], rays[i + di, j + dj]
                        phi = math.acos(np.dot(r1, r2) / np.linalg.norm(r1) / np.linalg.norm(r2))
                        s = np.linalg.norm(q) / np.linalg.norm(q - p) * math.sin(phi)
                        best = min(best, math.asin(min(1.0, s)))
            assert xi[i, j] == pytest.approx(math.pi - best, abs=1e-6)


def test_jump_edge_removes_flying_pixels_keeps_interior():
    d, fly, interior = _jump_scene()
    K = _K(1, d.shape[2], d.shape[3])
    fd, rm = jump_edge_filter(d, K)
    assert rm[fly].all(), "every flying pixel removed"
    assert not rm[interior].any(), "planar interiors kept"
    assert (fd[rm] == 0).all() and torch.equal(fd[~rm], d[~rm])
    # pi: most conservative, removes nothing
    assert not jump_edge_filter(d, K, xi_th=math.pi)[1].any()


def test_jump_edge_keeps_tilted_plane():
    """A plane at 60 deg incidence is no jump edge at the 170 deg setting (it is at ~82 deg)."""
    H, W = 30, 40
    K = _K(1, H, W)
    x = ((torch.arange(W, dtype=torch.float32) - K[0, 0, 2]) / K[0, 0, 0]).expand(H, W)
    # plane z = 2 + tan(60 deg) * X  ->  depth z = 2 / (1 - tan(60 deg) * x); keep incidence < 80 deg
    t = math.tan(math.radians(60))
    den = (1 - t * x)[None, None]
    d = torch.where(den > 0.5, 2.0 / den.clamp_min(0.5), torch.zeros_like(den))
    assert not jump_edge_filter(d, K)[1].any()
    assert jump_edge_filter(d, K, xi_th=math.radians(100))[1].any()


# ----------------------------------------------------------------------------- speckle
@pytest.mark.parametrize("backend", ["opencv", "scipy", "torch"])
def test_speckle_exact(backend):
    d, gt = _speckle_scene()
    K = _K(1, d.shape[2], d.shape[3])
    fd, rm = speckle_filter(d, K, d_th=0.2, s_min=50, backend=backend)
    assert torch.equal(rm, gt), "exactly the injected speckles are removed"
    assert torch.equal(fd, torch.where(gt, torch.zeros_like(d), d))
    # region sizes are exact
    _, sizes = speckle_labels(d, K, backend=backend)
    assert sizes[0, 0, 2, 2] == 1 and sizes[0, 0, 10, 20] == 10 and sizes[0, 0, 30, 40] == 21
    assert sizes[0, 0, 40, 55] == 80


def test_speckle_join_is_euclidean_and_strict():
    """Two pixels join iff their 3-D distance is < d_th (not <=, not depth difference only)."""
    H, W = 1, 2
    K = _K(1, H, W, f=1.0)  # rays (-0.5, 0, 1) and (0.5, 0, 1): lateral spacing = z
    d = torch.tensor([[[[1.0, 1.0]]]])  # 3-D distance exactly 1.0
    assert speckle_filter(d, K, d_th=1.0, s_min=2)[1].all()  # 1.0 is not < 1.0: two singletons
    assert not speckle_filter(d, K, d_th=1.01, s_min=2)[1].any()


def test_speckle_backends_agree_random():
    g = torch.Generator().manual_seed(3)
    d = 2 + 0.15 * torch.randn(2, 1, 30, 41, generator=g)
    d[torch.rand(d.shape, generator=g) < 0.1] = 0
    K = _K(2, 30, 41)
    ref = speckle_filter(d, K, d_th=0.2, s_min=5, backend="opencv")[1]
    for be in ("scipy", "torch"):
        assert torch.equal(speckle_filter(d, K, d_th=0.2, s_min=5, backend=be)[1], ref)
    la, sa = speckle_labels(d, K, backend="opencv")
    lb, sb = speckle_labels(d, K, backend="torch")
    assert torch.equal(sa, sb)
    # same partition: label pairs map one to one
    v = la >= 0
    pairs = torch.unique(torch.stack([la[v], lb[v]]), dim=1)
    assert pairs.shape[1] == torch.unique(la[v]).numel() == torch.unique(lb[v]).numel()


# ----------------------------------------------------------------------------- statistical outlier
def test_mean_neighbor_distance_exact_wall():
    z, f = 2.0, 60.0
    d = _wall(1, 10, 12, z)
    m = mean_neighbor_distance(d, _K(1, 10, 12, f), k=8)
    s = z / f
    expect = (4 * s + 4 * s * math.sqrt(2)) / 8
    assert torch.allclose(m[0, 0, 1:-1, 1:-1], torch.tensor(expect), rtol=1e-5)
    m4 = mean_neighbor_distance(d, _K(1, 10, 12, f), k=4)  # 4 nearest of the 3x3 window
    assert torch.allclose(m4[0, 0, 1:-1, 1:-1], torch.tensor(s), rtol=1e-5)
    m24 = mean_neighbor_distance(d, _K(1, 10, 12, f), k=24)
    assert torch.isfinite(m24).all() and (m24 > m).all()


def test_statistical_outlier_removes_isolated_outliers():
    d = _wall(1, 30, 40)
    gt = torch.zeros_like(d, dtype=torch.bool)
    for y, x in [(5, 5), (10, 30), (20, 12), (25, 35)]:
        d[0, 0, y, x] = 2.6
        gt[0, 0, y, x] = True
    K = _K(1, 30, 40)
    _, rm = statistical_outlier_filter(d, K, d_th=0.2)
    assert torch.equal(rm, gt)
    _, rm = statistical_outlier_filter(d, K, k=8, std_ratio=1.0)
    assert rm[gt].all()
    far = torch.nn.functional.max_pool2d(gt.float(), 5, stride=1, padding=2) == 0
    assert not rm[far].any()
    # an isolated valid pixel (no valid neighbour) is always an outlier
    d2 = torch.zeros(1, 1, 5, 5)
    d2[0, 0, 2, 2] = 1.0
    assert statistical_outlier_filter(d2, _K(1, 5, 5))[1][0, 0, 2, 2]


# ----------------------------------------------------------------------------- common behaviour
def _all_filters(d, K, a):
    return {
        "passthrough": passthrough_filter(d, z_max=1.8),
        "amplitude": amplitude_filter(d, a),
        "jump_edge": jump_edge_filter(d, K),
        "speckle": speckle_filter(d, K, s_min=5),
        "speckle_torch": speckle_filter(d, K, s_min=5, backend="torch"),
        "sor": statistical_outlier_filter(d, K),
        "sor_dth": statistical_outlier_filter(d, K, d_th=0.1),
    }


def test_batch_equals_one_by_one():
    g = torch.Generator().manual_seed(5)
    B, H, W = 3, 20, 26
    d = 1.5 + 0.3 * torch.rand(B, 1, H, W, generator=g)
    d[torch.rand(d.shape, generator=g) < 0.1] = 0
    d[1] = 0.0  # an all-invalid frame in the middle
    K = torch.cat([_K(1, H, W, f=40.0 + 10 * i) for i in range(B)])
    a = torch.rand(B, 1, H, W, generator=g) * 0.1
    full = _all_filters(d, K, a)
    for b in range(B):
        one = _all_filters(d[b:b + 1], K[b:b + 1], a[b:b + 1])
        for name in full:
            assert torch.equal(full[name][0][b:b + 1], one[name][0]), name
            assert torch.equal(full[name][1][b:b + 1], one[name][1]), name


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_shapes_dtypes_and_all_invalid(dtype):
    B, H, W = 2, 6, 7
    d = torch.zeros(B, 1, H, W, dtype=dtype)
    K = _K(B, H, W, dtype=dtype)
    a = torch.zeros_like(d)
    for name, (fd, rm) in _all_filters(d, K, a).items():
        assert fd.shape == d.shape and fd.dtype == dtype, name
        assert rm.shape == d.shape and rm.dtype == torch.bool, name
        assert (fd == 0).all() and not rm.any() and not torch.isnan(fd).any(), name
    assert torch.isfinite(jump_edge_angle(d, K)).all()
    fr = Frames.from_depth(d, K, amplitude=a)
    out, rm = filter_depth(fr, "tof")
    assert (out.depth == 0).all() and not rm.any() and not out.valid.any()


def test_single_pixel_and_nan_free():
    d = torch.ones(1, 1, 1, 1)
    K = _K(1, 1, 1)
    for name, (fd, rm) in _all_filters(d, K, torch.ones_like(d)).items():
        assert not torch.isnan(fd).any(), name
    assert speckle_filter(d, K, s_min=2)[1].all()


def test_bad_inputs():
    d, K = _wall(1, 6, 7), _K(1, 6, 7)
    with pytest.raises(ValueError, match="depth"):
        speckle_filter(d[0], K)  # wrong rank
    with pytest.raises(TypeError, match="depth"):
        jump_edge_filter(d.long(), K)
    with pytest.raises(TypeError, match="depth"):
        passthrough_filter(d.numpy())
    with pytest.raises(ValueError, match="K"):
        jump_edge_filter(d, K[:, :2])
    with pytest.raises(ValueError, match="K"):
        speckle_filter(d, _K(2, 6, 7))  # batch mismatch
    with pytest.raises(ValueError, match="K"):
        statistical_outlier_filter(d, K * torch.tensor([-1.0, 1, 1]).view(1, 3, 1))
    with pytest.raises(ValueError, match="d_th"):
        speckle_filter(d, K, d_th=0.0)
    with pytest.raises(TypeError, match="s_min"):
        speckle_filter(d, K, s_min=2.5)
    with pytest.raises(ValueError, match="backend"):
        speckle_filter(d, K, backend="gpu")
    with pytest.raises(ValueError, match="xi_th"):
        jump_edge_filter(d, K, xi_th=170.0)  # degrees by mistake
    with pytest.raises(ValueError, match="z_max"):
        passthrough_filter(d, z_min=3.0, z_max=2.0)
    with pytest.raises(ValueError, match="k"):
        statistical_outlier_filter(d, K, k=0)
    fr = Frames.from_depth(d, K)
    with pytest.raises(ValueError, match="cascade"):
        filter_depth(fr, "lidar")
    with pytest.raises(ValueError, match="unknown filter"):
        filter_depth(fr, [("median", {})])
    with pytest.raises(TypeError, match="frames"):
        filter_depth(d)
    with pytest.raises(TypeError, match="speckle"):
        filter_depth(fr, "tof", speckle=0.1)


def test_gradcheck_float64():
    """Filtered depth keeps the graph: kept pixels pass the gradient, removed ones are 0."""
    d = _wall(1, 8, 9, dtype=torch.float64)
    d[0, 0, 2, 2] = 1.5  # a speckle / outlier / jump: removed, zero gradient there
    d[0, 0, 6, 7] = 2.9
    K = _K(1, 8, 9, dtype=torch.float64)
    for fn in (
        lambda x: speckle_filter(x, K, s_min=3)[0],
        lambda x: jump_edge_filter(x, K)[0],
        lambda x: statistical_outlier_filter(x, K, d_th=0.2)[0],
        lambda x: passthrough_filter(x, z_max=2.5)[0],
    ):
        x = d.clone().requires_grad_(True)
        assert torch.autograd.gradcheck(fn, (x,), eps=1e-6, atol=1e-6)


# ----------------------------------------------------------------------------- cascade
def _tof_frames(B=2, H=40, W=48):
    d, fly, _ = _jump_scene(H, W)
    d = d.expand(B, 1, H, W).clone()
    spk = torch.zeros_like(d, dtype=torch.bool)
    spk[:, :, 3:5, 3:6] = True  # 6 px speckle 0.6 m in front of the wall
    d[spk] = 1.4
    amp = torch.full_like(d, 0.5)
    dark = torch.zeros_like(spk)
    dark[:, :, 32:36, 40:46] = True
    amp[dark] = 0.01
    fr = Frames.from_depth(d, _K(B, H, W), amplitude=amp)
    return fr, fly.expand_as(d), spk, dark


def test_filter_depth_tof_cascade():
    fr, fly, spk, dark = _tof_frames()
    out, rm = filter_depth(fr, "tof")
    assert rm[fly].all() and rm[spk].all() and rm[dark].all()
    assert torch.equal(out.valid, fr.valid & ~rm) and torch.equal(out.depth[rm], torch.zeros(int(rm.sum())))
    assert isinstance(out, Frames) and out.amplitude is fr.amplitude
    # equals running the steps by hand
    d1, r1 = jump_edge_filter(fr.depth, fr.K)
    d2, r2 = amplitude_filter(d1, fr.amplitude)
    d3, r3 = speckle_filter(d2, fr.K)
    assert torch.equal(out.depth, d3) and torch.equal(rm, r1 | r2 | r3)
    # "auto" picks tof when amplitude is present; module wrapper gives the same
    assert torch.equal(filter_depth(fr)[1], rm)
    assert torch.equal(DepthFilter("tof")(fr)[1], rm)
    # batch = one by one
    for b in range(fr.B):
        assert torch.equal(filter_depth(fr[b], "tof")[1], rm[b:b + 1])


def test_filter_depth_overrides_and_lists():
    fr, fly, spk, dark = _tof_frames(1)
    _, rm = filter_depth(fr, ["amplitude", "speckle"], speckle={"s_min": 3}, amplitude={"a_th": 0.005})
    assert not rm[spk].any() and not rm[dark].any()
    _, rm_def = filter_depth(fr, ["amplitude", "speckle"])
    assert rm_def[spk].all() and rm_def[dark].all()
    _, rm2 = filter_depth(fr, [("amplitude", {"a_th": 0.005}), {"name": "speckle_filter", "s_min": 3}])
    assert torch.equal(rm, rm2)
    # section overrides win over list kwargs
    _, rm4 = filter_depth(fr, [("speckle", {"s_min": 3})], speckle={"s_min": 7})
    assert rm4[spk].all()
    _, rm3 = filter_depth(fr, ["speckle"], speckle={"s_min": 7})
    assert rm3[spk].all() and not rm3[fly].any()
    _, none = filter_depth(fr, "none")
    assert not none.any()


def test_filter_depth_amplitude_missing():
    fr, *_ = _tof_frames(1)
    fr_na = Frames.from_depth(fr.depth, fr.K)
    with pytest.warns(UserWarning, match="amplitude"):
        out, rm = filter_depth(fr_na, "tof")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = filter_depth(fr, [("jump_edge", {}), ("speckle", {})])[1]
    assert torch.equal(rm, ref)
    with pytest.raises(ValueError, match="amplitude"):
        filter_depth(fr_na, ["jump_edge", "amplitude"])
    # auto without amplitude = structured light = passthrough 5 m
    d = fr_na.depth.clone()
    d[0, 0, 0, 0] = 7.0
    out, rm = filter_depth(fr_na.with_depth(d))
    assert rm.sum() == 1 and rm[0, 0, 0, 0]


def test_structured_light_default_passthrough():
    d = _wall(1, 4, 5)
    d[0, 0, 1, 1] = 5.5
    fr = Frames.from_depth(d, _K(1, 4, 5))
    out, rm = filter_depth(fr, "structured_light")
    assert rm.sum() == 1 and out.depth[0, 0, 1, 1] == 0
    assert CASCADES["structured_light"] == [("passthrough", {})]


def test_configs_match_signature_and_run():
    omegaconf = pytest.importorskip("omegaconf")
    sig = inspect.signature(filter_depth)
    keys = set(sig.parameters) - {"frames"}
    fr, fly, spk, dark = _tof_frames(1)
    for name in ("default", "tof", "structured_light"):
        cfg = omegaconf.OmegaConf.load(ROOT / "configs" / "filters" / f"{name}.yaml")
        assert set(cfg.keys()) == keys, name
        kw = omegaconf.OmegaConf.to_container(cfg, resolve=True)
        for fname, fkw in kw.items():  # every section is a valid kwargs set of its filter
            if fname != "cascade":
                fn = {"passthrough": passthrough_filter, "amplitude": amplitude_filter,
                      "jump_edge": jump_edge_filter, "speckle": speckle_filter,
                      "statistical_outlier": statistical_outlier_filter}[fname]
                params = inspect.signature(fn).parameters
                for k, v in fkw.items():
                    assert k in params and params[k].default == v, (name, fname, k)
        out, rm = filter_depth(fr, **kw)
        mod_rm = DepthFilter.from_config(cfg)(fr)[1]
        assert torch.equal(rm, mod_rm)
        if name in ("tof", "default"):
            assert rm[fly].all() and rm[spk].all() and rm[dark].all()


def test_chunked_batches_equal_whole_batch(monkeypatch):
    import env3d_torch.filters as F

    g = torch.Generator().manual_seed(7)
    B, H, W = 5, 12, 14
    d = 1.5 + 0.4 * torch.rand(B, 1, H, W, generator=g)
    d[torch.rand(d.shape, generator=g) < 0.1] = 0
    K = torch.cat([_K(1, H, W, f=40.0 + 5 * i) for i in range(B)])
    a = torch.rand(B, 1, H, W, generator=g) * 0.1
    whole = _all_filters(d, K, a)
    monkeypatch.setattr(F, "CHUNK_PIXELS", 2 * H * W)  # chunks of 2 frames
    chunked = _all_filters(d, K, a)
    for name in whole:
        assert torch.equal(whole[name][0], chunked[name][0]) and torch.equal(whole[name][1], chunked[name][1]), name
    x = d.double().requires_grad_(True)
    fd, rm = F.speckle_filter(x, K.double(), s_min=3)
    fd.sum().backward()
    assert rm.any() and torch.equal(x.grad, (~rm).double())  # kept pixels pass the gradient


def test_real_tum_frame_structured_light():
    """Real Kinect frame (TUM fr1/rpy): the structured-light cascade only drops z > 5 m, and the
    speckle filter keeps nearly everything of this clean sensor (skips without the data)."""
    cv2 = pytest.importorskip("cv2")
    from env3d_torch import data_root

    root = data_root()
    pngs = sorted((root / "tum_fr1_rpy" / "depth").glob("*.png")) if root is not None else []
    if not pngs:
        pytest.skip("TUM fr1/rpy data not available (set ENV3D_DATA)")
    raw = cv2.imread(str(pngs[0]), cv2.IMREAD_UNCHANGED)
    K = torch.tensor([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]])
    fr = Frames.from_depth(raw[::2, ::2].copy(), K * torch.tensor([[0.5], [0.5], [1.0]]), depth_scale=5000.0)
    out, rm = filter_depth(fr, "structured_light")
    assert torch.equal(rm, fr.valid & (fr.depth > 5.0))
    _, rs = speckle_filter(fr.depth, fr.K)
    assert float(rs.sum()) / float(fr.valid.sum()) < 0.01


def test_numpy_bool_passes_equal_torch_ops(monkeypatch):
    """On CPU the bool passes of the jump-edge and speckle filters use NumPy views; the torch ops
    (used on other devices) give the same masks."""
    import env3d_torch.filters as F

    g = torch.Generator().manual_seed(11)
    B, H, W = 3, 20, 27
    d = 1.0 + 2.0 * torch.rand(B, 1, H, W, generator=g)
    d[torch.rand(d.shape, generator=g) < 0.1] = 0
    d[:, :, 5:9, 5:12] = 1.2
    K = torch.cat([_K(1, H, W, f=30.0 + 10 * i) for i in range(B)])
    for dt in (torch.float32, torch.float64):
        x, Kx = d.to(dt), K.to(dt)
        np_res = [F.jump_edge_filter(x, Kx, xi) for xi in (2.6, 2.967, 3.1)] + [F.speckle_filter(x, Kx, dth, 4) for dth in (0.05, 0.3)]
        with monkeypatch.context() as m:
            m.setattr(F, "_np_ok", lambda *ts: False)
            t_res = [F.jump_edge_filter(x, Kx, xi) for xi in (2.6, 2.967, 3.1)] + [F.speckle_filter(x, Kx, dth, 4) for dth in (0.05, 0.3)]
        for (a0, a1), (b0, b1) in zip(np_res, t_res):
            assert torch.equal(a0, b0) and torch.equal(a1, b1)
        assert any(r[1].any() for r in np_res)
