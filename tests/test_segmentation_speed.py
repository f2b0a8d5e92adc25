"""Speed-path helpers of the GRG segmentation: NumPy index helpers equal their torch forms, and the
normal-noise calibration of the seed test (scale 1 under independent noise, > 1 under spatially
correlated sensor errors, which then still seed a rippled plane in the block stage)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from env3d_torch import Frames, SurfaceClass
from env3d_torch.segmentation import segment
from env3d_torch.segmentation import grg
from env3d_torch.segmentation.cells import flat_nonzero, lut_take, unique_keys


def test_flat_nonzero_and_lut_take_equal_torch():
    g = torch.Generator().manual_seed(0)
    for shape in ((0,), (7,), (13, 17), (3, 5, 4)):
        m = torch.rand(shape, generator=g) > 0.6
        assert torch.equal(flat_nonzero(m), torch.nonzero(m.reshape(-1)).squeeze(1))
        assert flat_nonzero(m).dtype == torch.int64
    m = torch.rand(20, 30, generator=g) > 0.5
    assert torch.equal(flat_nonzero(m[:, 1:]), torch.nonzero(m[:, 1:].reshape(-1)).squeeze(1))  # non-contiguous view
    lut = torch.randint(-1, 9, (12,), generator=g)
    idx = torch.randint(0, 12, (6, 7), generator=g)
    assert torch.equal(lut_take(lut, idx), lut[idx])
    blut = lut > 3
    assert torch.equal(lut_take(blut, idx), blut[idx])
    assert lut_take(lut, torch.zeros(0, dtype=torch.long)).numel() == 0


def test_unique_keys_equal_torch_unique():
    """The bincount form of torch.unique for keys in [0, K): the same sorted keys, inverse and counts
    (int64), for small and large ranges, empty input, 2-D keys and keys outside the range (torch's)."""
    g = torch.Generator().manual_seed(0)
    for n, K in ((1000, 50), (100000, 10000), (10, 10 ** 7), (0, 5)):
        k = torch.randint(0, K, (n,), generator=g)
        got, want = unique_keys(k, K, True, True), torch.unique(k, return_inverse=True, return_counts=True)
        assert all(torch.equal(a, b) and a.dtype == b.dtype for a, b in zip(got, want))
        assert torch.equal(unique_keys(k, K), torch.unique(k))
    k = torch.randint(0, 30, (4, 7), generator=g)
    got, want = unique_keys(k, 30, return_inverse=True), torch.unique(k, return_inverse=True)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1]) and got[1].shape == (4, 7)
    k = torch.tensor([3, -1, 2, 9])  # outside [0, 5): torch's result
    assert all(torch.equal(a, b) for a, b in zip(unique_keys(k, 5, True, True), torch.unique(k, return_inverse=True, return_counts=True)))


def test_normal_noise_scale_formula():
    Hc, Wc = 12, 16
    dn = torch.full((Hc, Wc), 0.01, dtype=torch.float64)
    interior = torch.ones(Hc, Wc, dtype=torch.bool)
    planar = torch.ones(Hc, Wc, dtype=torch.bool)
    for ratio, want in ((1.0, 1.0), (2.9, 1.0), (6.0, 2.0), (9.0, 3.0)):
        cs = torch.cos(torch.full((4, Hc, Wc), ratio * 0.01, dtype=torch.float64))
        assert abs(grg._normal_noise_scale(cs, dn, interior, planar) - want) < 1e-6
    # too few homogeneous pairs: no calibration
    few = torch.zeros(Hc, Wc, dtype=torch.bool)
    few[0, :5] = True
    cs = torch.cos(torch.full((4, Hc, Wc), 0.09, dtype=torch.float64))
    assert grg._normal_noise_scale(cs, dn, few, planar) == 1.0


def _plane_frame(corr: float, H=240, W=320, f=260.0, z0=2.0, seed=0):
    """A wall at ``z0`` (m), tilted by 20 deg about the vertical axis, seen by a structured-light
    sensor model: disparity error of 0.05 px, spatially correlated over ``corr`` px (Gaussian
    filtered white noise; 0 = none), quantised to 1/8 px."""
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    cx, cy = (W - 1) / 2, (H - 1) / 2
    x, y = (u - cx) / f, (v - cy) / f
    n = np.array([math.sin(math.radians(20.0)), 0.0, -math.cos(math.radians(20.0))])
    z = (n @ np.array([0.0, 0.0, z0])) / (n[0] * x + n[1] * y + n[2])
    fb = 0.075 * f  # baseline x focal length (m px)
    e = gaussian_filter(rng.normal(size=z.shape), corr) if corr > 0 else rng.normal(size=z.shape)
    disp = np.round((fb / z + 0.05 * e / e.std()) * 8) / 8
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    return Frames.from_depth(torch.from_numpy((fb / disp)[None].astype(np.float32)), torch.from_numpy(K[None].astype(np.float32)))


def _scales(monkeypatch):
    """The normal-noise scales the plane stages of ``segment()`` set (the frame's first)."""
    got = []
    orig = grg.plane_stage

    def rec(*a, **k):
        out = orig(*a, **k)
        got.append(out[2].normal_scale)
        return out

    monkeypatch.setattr(grg, "plane_stage", rec)
    return got


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("corr", [0.0, 2.0])
def test_wall_is_one_plane_and_the_normal_noise_scale_follows_the_noise(corr, compiled, monkeypatch):
    """Both forms of the seed blocks' tests (rings._seed_blocks_kernel and grg._seed_blocks)."""
    from env3d_torch.segmentation import rings
    from env3d_torch.segmentation.cells import NoiseModel

    if compiled and not rings.available():
        pytest.skip("numba not importable")
    if not compiled:  # no kernel arguments of the noise model: the tensor forms
        monkeypatch.setattr(NoiseModel, "kernel_args", lambda self: None)
    got = _scales(monkeypatch)
    res = segment(_plane_frame(corr))[0]
    # independent noise: the predicted normal error holds (scale 1, the test unchanged); spatially
    # correlated disparity errors tilt neighbouring blocks beyond it (scale > 1)
    assert (got[0] == 1.0) if corr == 0 else (got[0] > 1.3)
    lab = res.labels.numpy()
    ids, cnt = np.unique(lab[lab >= 0], return_counts=True)
    assert cnt.max() / lab.size > 0.95
    assert res.by_id(int(ids[cnt.argmax()])).cls == SurfaceClass.PLANE


@pytest.mark.parametrize("n", [40, 384, 385, 2048, 5000])
def test_skipped_cylinder_fit_advances_the_generator_as_the_fit(n):
    """A cylinder fit skipped by the quadric pre-test leaves the random stream where the fit would
    have: the fits after it are unchanged (labels identical with and without the pre-test)."""
    from env3d_torch.segmentation.classify import _skip_cylinder_fit, fit_cylinder

    t = torch.rand(n, generator=torch.Generator().manual_seed(n), dtype=torch.float64) * 2.0
    pts = torch.stack([0.1 * torch.cos(t), torch.linspace(-0.3, 0.3, n, dtype=torch.float64), 1.5 + 0.1 * torch.sin(t)], -1)
    axis = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    g1 = torch.Generator().manual_seed(7)
    fit_cylinder(pts, None, 1e-3, generator=g1, axis=axis, inliers=False)
    g2 = torch.Generator().manual_seed(7)
    _skip_cylinder_fit(n, g2)
    assert torch.equal(torch.randint(0, 1 << 30, (16,), generator=g1), torch.randint(0, 1 << 30, (16,), generator=g2))


@pytest.mark.parametrize("H,W", [(240, 320), (236, 318)])
def test_plane_stage_same_for_contiguous_and_strided_inputs_and_leaves_them_unchanged(H, W):
    """``plane_stage`` uses the frame's own buffers when it is whole blocks (no padded copy): the
    labels and models equal those of a strided (non-contiguous) copy of the same frame, which takes
    the padded path, and the inputs are not modified (also for frames of partial blocks)."""
    from env3d_torch.camera import unproject
    from env3d_torch.segmentation.grg import GRGParams

    fr = _plane_frame(0.0, H=H, W=W)
    P = (unproject(fr) * fr.valid)[0].contiguous()
    V = fr.valid[0, 0].contiguous()
    prm = GRGParams()  # the defaults (segmentation.DEFAULTS are its field defaults)
    P0, V0 = P.clone(), V.clone()
    L1, m1, _, ns1, s1 = grg.plane_stage(P, V, prm, 10)
    assert torch.equal(P, P0) and torch.equal(V, V0)
    Ps = P.transpose(1, 2).contiguous().transpose(1, 2)  # same values, strided
    Vs = V.t().contiguous().t()
    assert not Ps.is_contiguous() and not Vs.is_contiguous()
    L2, m2, _, ns2, s2 = grg.plane_stage(Ps, Vs, prm, 10)
    assert ns1 == ns2 and len(m1) == len(m2) > 0
    assert torch.equal(L1, L2) and torch.equal(s1, s2)
    assert torch.equal(m1.n, m2.n) and torch.equal(m1.d, m2.d)
    assert L1.shape == (H, W) and L1.dtype == torch.int64 and L1.is_contiguous()
