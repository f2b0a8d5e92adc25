import numpy as np
import pytest
import torch

from env3d_torch import Frames, SurfaceClass
from env3d_torch.features import PRESETS, classify_points, fpfh, load_preset, principal_curvatures, rsd

KM = np.array([[120.0, 0, 31.5], [0, 120.0, 23.5], [0, 0, 1]])
H, W = 48, 64


def _rays(H=H, W=W, K=KM):
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)


def sphere_scene(R=0.1, zc=0.8, back=1.0, H=H, W=W, K=KM):
    """Sphere of radius R at (0,0,zc) in front of the plane z = back; exact points and normals."""
    r = _rays(H, W, K)
    c = np.array([0.0, 0.0, zc])
    a = (r * r).sum(-1)
    b = -2 * r @ c
    disc = b * b - 4 * a * (c @ c - R * R)
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    hit = disc > 0
    z = np.where(hit, t, back)
    P = r * z[..., None]
    N = np.where(hit[..., None], (P - c) / R, np.array([0, 0, -1.0]))
    return P, N, hit


def cylinder_scene(R=0.08, zc=0.8, back=1.0, H=H, W=W, K=KM):
    """Vertical cylinder (axis y) of radius R at x = 0, z = zc, in front of the plane z = back."""
    r = _rays(H, W, K)
    a = r[..., 0] ** 2 + r[..., 2] ** 2
    b = -2 * zc * r[..., 2]
    disc = b * b - 4 * a * (zc * zc - R * R)
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    hit = disc > 0
    z = np.where(hit, t, back)
    P = r * z[..., None]
    N = np.where(hit[..., None], np.stack([P[..., 0], 0 * P[..., 1], P[..., 2] - zc], -1) / R, np.array([0, 0, -1.0]))
    return P, N, hit


def T(x):
    return torch.tensor(np.ascontiguousarray(x.transpose(2, 0, 1)))[None]


def interior(hit, m=4):
    """Pixels at least m pixels inside the object's silhouette and m from the image border."""
    from scipy.ndimage import binary_erosion

    h = binary_erosion(hit, iterations=m)
    h[:m] = h[-m:] = False
    h[:, :m] = h[:, -m:] = False
    return torch.tensor(h)[None, None]


def test_principal_curvatures_plane_cylinder_sphere():
    kw = dict(r_f=0.03, pixel_radius=6, pixel_step=1)
    P, N, hit = cylinder_scene()
    cmax, cmin, d, ok = principal_curvatures(T(P), T(N), **kw)
    assert cmax.shape == (1, 1, H, W) and d.shape == (1, 3, H, W)
    cyl = interior(hit) & ok
    flat = interior(~hit) & ok
    assert cyl.sum() > 100 and flat.sum() > 100
    assert cmax[flat].max() < 1e-9  # plane: no curvature
    assert (cmax[cyl] / cmin[cyl].clamp_min(1e-12)).median() > 7.0  # cylinder: one curved direction
    assert d[:, 1:2][cyl].abs().median() < 0.05  # max curvature across the (y) axis
    P, N, hit = sphere_scene()
    cmax, cmin, d, ok = principal_curvatures(T(P), T(N), **kw)
    sph = interior(hit) & ok
    ratio = cmax[sph] / cmin[sph].clamp_min(1e-12)
    assert ratio.median() < 2.0  # sphere: both directions alike
    # curvature grows as the radius shrinks
    P2, N2, hit2 = sphere_scene(R=0.06)
    cmax2, _, _, ok2 = principal_curvatures(T(P2), T(N2), **kw)
    assert cmax2[interior(hit2) & ok2].median() > cmax[sph].median()


def test_rsd_radii():
    kw = dict(r_f=0.03, pixel_radius=6, pixel_step=1)
    for R in (0.05, 0.1):
        P, N, hit = sphere_scene(R=R)
        r_min, r_max, ok = rsd(T(P), T(N), **kw)
        m = interior(hit) & ok
        assert abs(float(r_min[m].median()) - R) < 0.2 * R
        assert abs(float(r_max[m].median()) - R) < 0.2 * R
    P, N, hit = cylinder_scene(R=0.06)
    r_min, r_max, ok = rsd(T(P), T(N), **kw)
    m = interior(hit) & ok
    assert abs(float(r_min[m].median()) - 0.06) < 0.012
    assert float(r_max[m].median()) > 4.75 * 0.06  # cylinder: large ratio
    flat = interior(~hit) & ok
    assert torch.allclose(r_min[flat], torch.full_like(r_min[flat], 1.0))  # plane: capped radius


def test_fpfh_matches_open3d():
    o3d = pytest.importorskip("open3d")
    Hs, Ws = 24, 32
    K = np.array([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]])
    P, N, _ = sphere_scene(R=0.3, zc=1.2, back=1.4, H=Hs, W=Ws, K=K)
    rf = 0.08
    F, ok = fpfh(T(P), T(N), r_f=rf, pixel_radius=8, pixel_step=1, weight_power=2, normalize=True)
    assert F.shape == (1, 33, Hs, Ws) and ok.all()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P.reshape(-1, 3)))
    pc.normals = o3d.utility.Vector3dVector(N.reshape(-1, 3))
    ref = np.asarray(o3d.pipelines.registration.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamRadius(rf)).data)
    ref = ref.T.reshape(Hs, Ws, 33)
    ours = F[0].permute(1, 2, 0).numpy()
    rel = np.abs(ours - ref).sum(-1) / np.abs(ref).sum(-1)
    assert np.median(rel) < 1e-6 and rel.max() < 0.05
    # source convention (6.45/6.46): 33 bins, each 11-bin SPFH block sums to 100 on its own
    F1, _ = fpfh(T(P), T(N), r_f=rf, pixel_radius=8, pixel_step=1)
    assert torch.isfinite(F1).all() and (F1 >= 0).all()


def _render(preset="table", view="near", H=120, W=160):
    synth = pytest.importorskip("env3d_torch.data.synthetic")
    scene = synth.make_preset(preset, view, seed=0)
    return synth.render(scene, H=H, W=W)


@pytest.mark.parametrize("method", ["pc", "rsd"])
def test_classify_synthetic_scene(method):
    r = _render()
    fr = r.frames()
    lab = classify_points(fr, method=method, preset="near")
    assert lab.shape == (1, 120, 160) and lab.dtype == torch.int64
    gt = r.surface_class
    assert (lab[~fr.valid[:, 0]] == -1).all()
    both = (gt >= 0) & (lab >= 0)
    acc = (lab[both] == gt[both]).float().mean()
    assert acc > 0.75
    planes = both & (gt == int(SurfaceClass.PLANE))
    assert (lab[planes] == int(SurfaceClass.PLANE)).float().mean() > 0.85
    edges = both & (gt == int(SurfaceClass.EDGE))
    sharp = (lab[edges] == int(SurfaceClass.EDGE)) | (lab[edges] == int(SurfaceClass.CORNER))
    assert sharp.float().mean() > 0.5


def test_classify_batch_points_and_errors():
    r = _render(H=60, W=80)
    fr = r.frames()
    fr2 = Frames.cat([fr, fr.with_depth(torch.zeros_like(fr.depth))])
    lab = classify_points(fr2)
    assert (lab[1] == -1).all()  # all-invalid frame: no classes, no crash
    assert torch.equal(lab[0:1], classify_points(fr))
    # points + normals input
    from env3d_torch import unproject
    from env3d_torch.normals import normals as nrm

    n, v = nrm(fr)
    lab2 = classify_points(unproject(fr), normals=n, valid=v, K=fr.K, pixel_radius=3)
    assert lab2.shape == (1, 60, 80)
    with pytest.raises(TypeError, match="c_min_lo"):
        classify_points(fr, c_min_lo=0.1)
    with pytest.raises(ValueError, match="method"):
        classify_points(fr, method="fpfh")
    with pytest.raises(ValueError, match="preset"):
        classify_points(fr, preset="mid")
    with pytest.raises(TypeError, match="frames"):
        classify_points(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="r_f"):
        principal_curvatures(unproject(fr), n, r_f=-1.0, pixel_radius=2)
    with pytest.raises(ValueError, match="normals"):
        rsd(unproject(fr), n[..., :10], pixel_radius=2)
    # stricter plane threshold -> fewer planes
    few = classify_points(fr, c_min_low=1e-6)
    assert (few == int(SurfaceClass.PLANE)).sum() < (lab[0:1] == int(SurfaceClass.PLANE)).sum()


def test_presets_match_table_6_4():
    assert load_preset("near", "pc") == PRESETS["near"]["pc"]
    assert load_preset("far", "rsd") == PRESETS["far"]["rsd"]
    assert PRESETS["near"]["pc"]["c_min_low"] == 0.02 and PRESETS["far"]["pc"]["c_min_high"] == 0.12
    assert PRESETS["near"]["rsd"]["x_cy_s"] == 4.75 and PRESETS["near"]["pc"]["x_e_co"] == 2.75


def test_principal_curvatures_gradcheck():
    P, N, _ = sphere_scene(R=0.05, H=6, W=7, K=np.array([[12.0, 0, 3.0], [0, 12.0, 2.5], [0, 0, 1]]))
    rng = np.random.default_rng(0)
    N = N + rng.normal(0, 0.05, N.shape)
    N /= np.linalg.norm(N, axis=-1, keepdims=True)
    Pt, Nt = T(P), T(N).requires_grad_(True)

    def f(n):
        cmax, cmin, _, _ = principal_curvatures(Pt, n, r_f=1.0, pixel_radius=1)
        return cmax, cmin

    assert torch.autograd.gradcheck(f, (Nt,), eps=1e-6, atol=1e-5)
