import math

import numpy as np
import pytest
import torch

import env3d_torch
from env3d_torch import Frames, unproject
from env3d_torch.normals import normals, normals_nnb, normals_pca, sym3_eig

H, W = 40, 48
KM = np.array([[60.0, 0, 23.5], [0, 60.0, 19.5], [0, 0, 1]])


def _rays(H=H, W=W, K=KM):
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)


def plane_depth(n, d, H=H, W=W, K=KM):
    """Depth of the plane n.x + d = 0."""
    den = _rays(H, W, K) @ np.asarray(n, np.float64)
    z = -d / den
    return np.where(z > 0, z, 0.0)


def unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def ang_err(N, V, n_gt):
    """Angles (deg) between normals (B,3,H,W) at valid pixels and n_gt (3,) or (H,W,3)."""
    N = N[0].detach().double().numpy().transpose(1, 2, 0)
    V = V[0, 0].numpy()
    g = np.broadcast_to(np.asarray(n_gt), N.shape)
    c = (N[V] * g[V]).sum(-1)
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


N_TILT = unit([0.4, -0.3, -1.0])
METHODS = ["nnb", "integral", "pca"]


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_exact_plane(method, dtype):
    z = plane_depth(N_TILT, 1.2)
    fr = Frames.from_depth(torch.tensor(z, dtype=dtype)[None], torch.tensor(KM, dtype=dtype)[None])
    N, V = normals(fr, method=method)
    assert N.shape == (1, 3, H, W) and V.shape == (1, 1, H, W) and N.dtype == dtype and V.dtype == torch.bool
    e = ang_err(N, V, N_TILT)
    assert V.float().mean() > (0.3 if method == "integral" else 0.99)
    assert e.max() < (0.05 if dtype == torch.float32 else 1e-5)
    nn = N.norm(dim=1, keepdim=True)
    assert torch.allclose(nn[V], torch.ones_like(nn[V]), atol=1e-5)
    assert (N[~V.expand_as(N)] == 0).all()
    P = unproject(fr)
    assert ((N * P).sum(1, keepdim=True)[V] < 0).all()  # towards the camera


def test_sphere_curved_surface():
    # sphere of radius 0.5 at (0, 0, 1.5): normals (p - c)/R, towards the camera
    R, c = 0.5, np.array([0.0, 0.0, 1.5])
    r = _rays()
    a = (r * r).sum(-1)
    b = -2 * r @ c
    cc = c @ c - R * R
    disc = b * b - 4 * a * cc
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    z = np.where(disc > 0, t, 0.0)
    P = r * z[..., None]
    gt = (P - c) / R
    fr = Frames.from_depth(torch.tensor(z)[None], torch.tensor(KM)[None])
    for method in METHODS:
        N, V = normals(fr, method=method, **({"z_th": 0.2} if method != "integral" else {"depth_change_factor": 0.2}))
        # interior of the sphere disk (away from the silhouette)
        inner = torch.tensor(disc > 0.3 * disc.max())[None, None]
        e = ang_err(N, V & inner, gt)
        assert e.size > 50 and np.median(e) < 1.0, method


def test_noisy_wall_nnb_beats_noise():
    """Structured-light noise on a 30-degree wall at 1.5 m (the check's protocol, smaller image)."""
    rng = np.random.default_rng(0)
    K = np.array([[525.0, 0, 79.5], [0, 525, 59.5], [0, 0, 1]])
    n_gt = np.array([math.sin(math.radians(30)), 0, -math.cos(math.radians(30))])
    z = plane_depth(n_gt, 1.5, 120, 160, K)
    zn = np.round((z + rng.normal(0, 1.425e-3 * z**2)) * 5000) / 5000
    fr = Frames.from_depth(zn[None].astype(np.float32), K[None].astype(np.float32))
    e = {}
    for m in METHODS:
        N, V = normals(fr, method=m)
        e[m] = ang_err(N, V, n_gt)
    assert e["nnb"].mean() <= 1.2 * e["pca"].mean()
    assert (e["nnb"] < 14).mean() >= 0.9
    assert e["nnb"].size == 120 * 160  # NNB covers every pixel of the wall


def _step_scene():
    """Two fronto-parallel planes: left half at 1.0 m, right half at 1.5 m, with a hole."""
    z = np.full((H, W), 1.0)
    z[:, W // 2 :] = 1.5
    z[10:14, 8:12] = 0.0
    return z


@pytest.mark.parametrize("method", ["nnb", "pca"])
def test_normals_next_to_depth_edges_and_holes(method):
    z = _step_scene()
    fr = Frames.from_depth(torch.tensor(z, dtype=torch.float32)[None], torch.tensor(KM, dtype=torch.float32)[None])
    N, V = normals(fr, method=method)
    valid = torch.tensor(z > 0)[None, None]
    assert torch.equal(V, valid)  # every measured pixel gets a normal, also at the step and the hole
    e = ang_err(N, V, [0, 0, -1])
    assert e.max() < 0.05
    # the columns right at the step
    assert V[0, 0, :, W // 2 - 1 : W // 2 + 1].all()


def test_integral_needs_full_window():
    z = _step_scene()
    fr = Frames.from_depth(torch.tensor(z, dtype=torch.float32)[None], torch.tensor(KM, dtype=torch.float32)[None])
    N, V = normals(fr, method="integral", window=5)
    h2 = 2 * (5 // 2)
    assert not V[0, 0, :, W // 2 - h2 : W // 2 + h2].any()  # no normals across the depth jump
    assert not V[0, 0, 10 - h2 : 14 + h2, 8 - h2 : 12 + h2].any()  # nor around the hole
    assert not V[0, 0, :h2].any() and not V[0, 0, :, -h2:].any()  # nor at the image border
    assert V.any()
    e = ang_err(N, V, [0, 0, -1])
    assert e.max() < 0.05


def test_pinhole_generic_and_exact_paths_agree():
    rng = np.random.default_rng(1)
    z = plane_depth(N_TILT, 1.2) + rng.normal(0, 0.002, (H, W))
    z[:, 30:] += 0.3
    z[5:9, 5:20] = 0
    z[rng.random((H, W)) < 0.05] = 0
    for kw in [{}, {"radius": 4, "s_f": 2, "s_p": 2}, {"radius": 4, "s_f": 2, "s_p": 1}]:
        fr = Frames.from_depth(torch.tensor(z)[None], torch.tensor(KM)[None])
        P = unproject(fr)
        n0, v0 = normals_nnb(P, fr.valid, exact=True, **kw)
        n1, v1 = normals_nnb(P, fr.valid, **kw)
        n2, v2 = normals_nnb(P, fr.valid, K=fr.K, **kw)
        assert torch.equal(v0, v1) and torch.equal(v0, v2)
        assert (n0 - n1).abs().max() < 1e-9 and (n0 - n2).abs().max() < 1e-9


def test_batch_consistency():
    z1 = plane_depth(N_TILT, 1.2)
    z2 = _step_scene()
    z = torch.tensor(np.stack([z1, z2]), dtype=torch.float32)
    fr = Frames.from_depth(z, torch.tensor(KM, dtype=torch.float32))
    for m in METHODS:
        Nb, Vb = normals(fr, method=m)
        for i in range(2):
            Ni, Vi = normals(fr[i], method=m)
            assert torch.equal(Vb[i : i + 1], Vi)
            assert torch.allclose(Nb[i : i + 1], Ni, atol=1e-6)


@pytest.mark.parametrize("method", METHODS)
def test_all_invalid_and_tiny_frames(method):
    fr = Frames.from_depth(torch.zeros(2, 1, H, W), torch.tensor(KM, dtype=torch.float32))
    N, V = normals(fr, method=method)
    assert not V.any() and (N == 0).all() and torch.isfinite(N).all()
    fr = Frames.from_depth(torch.ones(1, 1, 3, 2), torch.tensor(KM, dtype=torch.float32))
    N, V = normals(fr, method=method)
    assert N.shape == (1, 3, 3, 2) and torch.isfinite(N).all()


def test_gradcheck_wrt_depth():
    rng = np.random.default_rng(2)
    K = torch.tensor([[8.0, 0, 4.5], [0, 8.0, 3.5], [0, 0, 1]], dtype=torch.float64)
    base = plane_depth(N_TILT, 1.0, 8, 10, K.numpy()) + rng.normal(0, 0.01, (8, 10))
    base[3, 4] = 0.0  # a hole, so the exact (gathered) path is exercised too
    d0 = torch.tensor(base)[None, None]
    mask = d0 > 0

    for method, kw in [("nnb", {"radius": 1}), ("integral", {"window": 3, "depth_change_factor": 0.5}), ("pca", {"radius": 1, "z_th": 0.5})]:
        def f(d):
            fr = Frames(depth=torch.where(mask, d, d0), K=K[None], valid=mask)
            N, V = normals(fr, method=method, **kw)
            return N

        d = d0.clone().requires_grad_(True)
        assert torch.autograd.gradcheck(f, (d,), eps=1e-6, atol=1e-5), method


def test_entry_point_errors_and_exports():
    fr = Frames.from_depth(torch.ones(1, 1, 8, 8), torch.tensor(KM, dtype=torch.float32))
    with pytest.raises(TypeError, match="radiuss"):
        normals(fr, radiuss=3)
    with pytest.raises(TypeError, match="window"):
        normals(fr, method="nnb", window=3)
    with pytest.raises(ValueError, match="method"):
        normals(fr, method="sobel")
    with pytest.raises(TypeError, match="frames"):
        normals(np.ones((8, 8)))
    with pytest.raises(ValueError, match="z_th"):
        normals(fr, z_th=0)
    with pytest.raises(ValueError, match="window"):
        normals(fr, method="integral", window=4)
    with pytest.raises(TypeError, match="points"):
        normals_pca(np.ones((1, 3, 4, 4)))
    # the package export resolves to the function, and the module is callable too
    f = env3d_torch.normals
    N1, _ = f(fr)
    N2, _ = env3d_torch.normals(fr)
    assert torch.equal(N1, N2)
    # points tensor input
    N3, _ = normals(unproject(fr))
    assert torch.allclose(N1, N3, atol=1e-6)


def test_sym3_eig_matches_eigh():
    g = torch.Generator().manual_seed(0)
    A = torch.randn(200, 3, 3, generator=g, dtype=torch.float64)
    A = A @ A.transpose(1, 2)
    C = torch.stack([A[:, 0, 0], A[:, 1, 1], A[:, 2, 2], A[:, 0, 1], A[:, 0, 2], A[:, 1, 2]], -1)
    lam, e3 = sym3_eig(C)
    w, V = torch.linalg.eigh(A)
    assert torch.allclose(lam, w.flip(-1), atol=1e-8)
    assert torch.allclose((e3 * V[..., 0]).sum(-1).abs(), torch.ones(200, dtype=torch.float64), atol=1e-6)


def test_pca_curvature():
    z = plane_depth(N_TILT, 1.2)
    fr = Frames.from_depth(torch.tensor(z)[None], torch.tensor(KM)[None])
    n, v, c = normals_pca(unproject(fr), fr.valid, return_curvature=True)
    assert c.shape == (1, 1, H, W) and c[v].max() < 1e-8


def test_worker_threads_give_the_same_normals(monkeypatch):
    rng = np.random.default_rng(3)
    z = plane_depth(N_TILT, 1.2) + rng.normal(0, 0.002, (H, W))
    z[rng.random((H, W)) < 0.05] = 0
    fr = Frames.from_depth(torch.tensor(z, dtype=torch.float32)[None].repeat(2, 1, 1), torch.tensor(KM, dtype=torch.float32))
    n1, v1 = normals(fr)
    monkeypatch.setenv("ENV3D_NORMALS_WORKERS", "2")
    n2, v2 = normals(fr)
    assert torch.equal(v1, v2) and torch.equal(n1, n2)


def test_import_forms():
    import importlib

    import env3d_torch
    from env3d_torch import normals as f

    # the package attribute is the function (it shadows the submodule of the same name) ...
    assert callable(f) and f is env3d_torch.normals
    # ... and the submodule stays importable
    assert importlib.import_module("env3d_torch.normals").normals is f


def _scene_640x480(seed=0):
    """A 640x480 frame with a tilted plane, a depth step, holes, speckle-like invalid pixels and
    an invalid border strip (every branch of the compiled NNB path)."""
    rng = np.random.default_rng(seed)
    K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    z = plane_depth(N_TILT, 1.5, 480, 640, K) + rng.normal(0, 0.002, (480, 640))
    z[:, 400:] += 0.3
    z[100:140, 50:200] = 0
    z[rng.random((480, 640)) < 0.03] = 0
    z[:, :5] = 0
    return z, K


def test_compiled_fast_path_matches_eager(monkeypatch):
    """The torch.compile fast path (no grad, frames >= 100k pixels) equals the eager path."""
    from env3d_torch import _compile

    z, K = _scene_640x480()
    K2 = K.copy()
    K2[0, 0], K2[0, 2] = 520.0, 322.0
    fr = Frames.from_depth(torch.tensor(np.stack([z, z[::-1].copy()]), dtype=torch.float32),
                           torch.tensor(np.stack([K, K2]), dtype=torch.float32))
    monkeypatch.setenv("ENV3D_COMPILE", "1")
    Nc, Vc = normals(fr)
    if "nnb_dense" in _compile._FAILED or "nnb_patch" in _compile._FAILED:
        pytest.skip("torch.compile is not available here (the eager fallback ran)")
    Ne, Ve = normals(fr, compile=False)  # eager
    assert torch.equal(Vc, Ve)
    assert (Nc - Ne).abs().max() < 1e-5
    assert Vc.float().mean() > 0.8 and torch.isfinite(Nc).all()
    assert ((Nc == 0).all(1, keepdim=True) == ~Vc).all()
    monkeypatch.setenv("ENV3D_COMPILE", "0")
    N0, V0 = normals(fr)
    assert torch.equal(N0, Ne) and torch.equal(V0, Ve)
    with pytest.raises(TypeError, match="compile"):
        normals(fr, compile="yes")


def test_compile_failure_falls_back_to_eager(monkeypatch):
    from env3d_torch import _compile

    def broken(*a, **k):
        raise RuntimeError("no compiler")

    monkeypatch.setattr(torch, "compile", broken)
    monkeypatch.setattr(_compile, "_FAILED", set())
    monkeypatch.setattr(_compile, "_CACHE", {})
    monkeypatch.setenv("ENV3D_COMPILE", "1")
    with pytest.warns(RuntimeWarning, match="eager"):
        assert _compile.call_compiled("k", 1, lambda x: x + 1, torch.ones(2)) is None
    assert "k" in _compile._FAILED
    assert _compile.call_compiled("k", 1, lambda x: x + 1, torch.ones(2)) is None  # no retry, no warning
    monkeypatch.setenv("ENV3D_COMPILE", "0")
    assert not _compile.compile_enabled()
    # normals of a large frame still work (eager) when compiling fails
    monkeypatch.setenv("ENV3D_COMPILE", "1")
    monkeypatch.setenv("ENV3D_COMPILE_MIN_PIXELS", "1000")
    z = plane_depth(N_TILT, 1.2)
    fr = Frames.from_depth(torch.tensor(z, dtype=torch.float32)[None], torch.tensor(KM, dtype=torch.float32))
    with pytest.warns(RuntimeWarning):
        N, V = normals(fr)
    monkeypatch.setenv("ENV3D_COMPILE", "0")
    N0, V0 = normals(fr)
    assert torch.equal(N, N0) and torch.equal(V, V0)
