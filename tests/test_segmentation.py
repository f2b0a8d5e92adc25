"""GRG segmentation: accuracy on exact synthetic scenes, batch/determinism, errors, empty input."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import env3d_torch
from env3d_torch import Frames, SurfaceClass
from env3d_torch.segmentation import segment, DEFAULTS


# ------------------------------------------------------------------ tiny exact ray caster
def _rays(H, W, f):
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    cx, cy = (W - 1) / 2, (H - 1) / 2
    return np.stack([(u - cx) / f, (v - cy) / f, np.ones_like(u)], -1), np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])


def _cast(H, W, f, planes=(), cylinders=(), noise=0.0, seed=0):
    """planes: (n, d, inside(x)->bool mask or None, id); cylinders: (axis, origin, r, hmin, hmax, id).
    Returns depth, K, label image (-1 background)."""
    r, K = _rays(H, W, f)
    t = np.full((H, W), np.inf)
    lab = np.full((H, W), -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        for n, d, inside, k in planes:
            n = np.asarray(n, float)
            den = r @ n
            tt = -d / den
            x = r * tt[..., None]
            ok = (tt > 0) & np.isfinite(tt)
            if inside is not None:
                ok &= inside(x)
            better = ok & (tt < t)
            t, lab = np.where(better, tt, t), np.where(better, k, lab)
        for a, o, rad, h0, h1, k in cylinders:
            a, o = np.asarray(a, float), np.asarray(o, float)
            rp = r - (r @ a)[..., None] * a
            op = -o + (o @ a) * a
            A = (rp * rp).sum(-1)
            B = 2 * (rp * op).sum(-1)
            C = (op * op).sum() - rad * rad
            disc = B * B - 4 * A * C
            tt = (-B - np.sqrt(np.maximum(disc, 0))) / (2 * A)
            h = (r * tt[..., None] - o) @ a
            ok = (disc > 0) & (tt > 0) & (h > h0) & (h < h1)
            better = ok & (tt < t)
            t, lab = np.where(better, tt, t), np.where(better, k, lab)
    z = np.where(np.isfinite(t), t, 0.0)  # ray z component is 1 -> t is depth
    if noise > 0:
        z = np.where(z > 0, z + np.random.default_rng(seed).normal(0, noise, z.shape), 0.0)
    return z.astype(np.float32), K.astype(np.float32), lab


def _rot(yaw, pitch):
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    return Rx @ Ry


def box_scene(H=120, W=160, f=150.0, noise=5e-4, seed=0):
    """A 0.5 m cube at 1.6 m, turned so that 3 faces are visible, in front of a far wall."""
    R = _rot(math.radians(35), math.radians(-30))
    c = np.array([0.0, 0.0, 1.6])
    h = 0.25
    planes, truth = [], {}
    for k in range(3):
        for s in (-1, 1):
            n = s * R[:, k]
            p0 = c + h * n
            d = -n @ p0
            if n @ p0 >= 0:  # face turned away from the camera
                continue

            def inside(x, k=k):
                q = (x - c) @ R  # box coordinates
                return np.all(np.abs(np.delete(q, k, -1)) <= h, -1)

            fid = len(truth)
            planes.append((n, d, inside, fid))
            truth[fid] = (n, d)
    planes.append(((0, 0, -1.0), 4.0, None, 9))  # wall at z = 4
    z, K, lab = _cast(H, W, f, planes, noise=noise, seed=seed)
    return z, K, lab, truth


def can_scene(H=120, W=160, f=220.0, r=0.05, noise=5e-4, seed=0):
    """An upright can (r, 0.3 m tall) 0.9 m ahead, a wall at 1.4 m behind it."""
    z, K, lab = _cast(H, W, f, planes=[((0, 0, -1.0), 1.4, None, 9)],
                      cylinders=[((0, 1.0, 0), (0.0, 0.0, 0.9), r, -0.15, 0.15, 1)], noise=noise, seed=seed)
    return z, K, lab


def _frames(z, K, **kw):
    return Frames.from_depth(torch.from_numpy(z)[None], torch.from_numpy(K)[None], **kw)


def _best(labels, gt):
    L = labels.numpy()
    gt = gt.numpy() if torch.is_tensor(gt) else np.asarray(gt)
    gt = gt.reshape(L.shape).astype(bool)
    ids, cnt = np.unique(L[gt & (L >= 0)], return_counts=True)
    if len(ids) == 0:
        return -1, 0.0, 0.0
    sid = ids[cnt.argmax()]
    return int(sid), cnt.max() / gt.sum(), cnt.max() / (L == sid).sum()


def _angle(a, b):
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    return math.degrees(math.acos(min(1.0, abs(float(a @ b)))))


# ------------------------------------------------------------------------------ accuracy
def test_box_three_faces_are_planes_with_correct_parameters():
    z, K, lab, truth = box_scene()
    res = segment(_frames(z, K))[0]
    assert res.labels.shape == z.shape and res.labels.dtype == torch.int64
    found = 0
    for fid, (n, d) in truth.items():
        sid, cover, purity = _best(res.labels, lab == fid)
        assert cover > 0.85 and purity > 0.95, (fid, cover, purity)
        sg = res.by_id(sid)
        assert sg.cls == SurfaceClass.PLANE
        nn = sg.params["normal"].numpy()
        assert _angle(nn, n) < 1.0
        assert float(nn @ sg.centroid.numpy()) < 0  # towards the camera
        # same orientation convention -> d comparable
        assert abs(float(sg.params["d"]) - d) < 3e-3
        assert sg.hull is not None and sg.hull.shape[1] == 3
        found += 1
    assert found == 3


def test_can_is_one_cylinder_with_radius_and_axis():
    z, K, lab = can_scene()
    res = segment(_frames(z, K))[0]
    sid, cover, purity = _best(res.labels, lab == 1)
    assert cover > 0.7 and purity > 0.9
    sg = res.by_id(sid)
    assert sg.cls == SurfaceClass.CYLINDER and "cyl" in str(sg.cls)
    assert abs(float(sg.params["radius"]) - 0.05) < 3e-3
    assert _angle(sg.params["axis"].numpy(), (0, 1, 0)) < 3.0
    h = sg.params["height"]
    assert h.shape == (2,) and float(h[1] - h[0]) > 0.2


def test_cylinder_hull_lies_on_the_cylinder():
    """A can's hull is lifted onto its cylinder (rays intersected with it, the silhouette vertices
    radially onto it): every vertex at the radius from the axis, on the camera's side, and near
    the segment's own points."""
    z, K, lab = can_scene()
    fr = _frames(z, K)
    res = segment(fr)[0]
    sid, _, _ = _best(res.labels, lab == 1)
    sg = res.by_id(sid)
    assert sg.cls == SurfaceClass.CYLINDER and sg.hull is not None and sg.hull.shape[0] >= 4
    a, o, r = sg.params["axis"].double(), sg.params["origin"].double(), float(sg.params["radius"])
    h = sg.hull.double()
    q = h - o
    dist = torch.linalg.vector_norm(q - (q @ a)[:, None] * a, dim=-1)
    assert torch.allclose(dist, torch.full_like(dist, r), atol=1e-6)
    assert bool((h[:, 2] > 0).all()) and float(torch.linalg.vector_norm(h, dim=-1).max()) < float(torch.linalg.vector_norm(o)) + 0.2
    pts = (env3d_torch.unproject(fr) * fr.valid)[0].reshape(3, -1)[:, (res.labels == sid).reshape(-1)].T.double()
    assert float(torch.cdist(h, pts).min(1).values.max()) < 0.01  # within 1 cm of the can's points
    # lift_cylinder itself: a ray through the axis meets the surface at the radius in front of it
    from env3d_torch.segmentation.contours import lift_cylinder

    K0 = torch.tensor([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]], dtype=torch.float64)
    p = lift_cylinder(np.array([[50.0, 50.0], [95.0, 50.0]]), K0, torch.tensor([[0.0, 1, 0]] * 2, dtype=torch.float64),
                      torch.tensor([[0.0, 0, 2]] * 2, dtype=torch.float64), torch.tensor([0.1, 0.1], dtype=torch.float64))
    assert torch.allclose(p[0], torch.tensor([0.0, 0, 1.9], dtype=torch.float64), atol=1e-12)
    q1 = p[1] - torch.tensor([0.0, 0, 2], dtype=torch.float64)
    assert abs(float(torch.hypot(q1[0], q1[2])) - 0.1) < 1e-12  # the ray misses: radially onto the surface


def test_lift_cylinder_gradcheck():
    """lift_cylinder is differentiable in the cylinder's axis, origin and radius (float64), for a ray
    that meets the cylinder and one that misses it."""
    from env3d_torch.segmentation.contours import lift_cylinder

    K0 = torch.tensor([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]], dtype=torch.float64)
    uv = np.array([[52.0, 40.0], [56.5, 60.0]])  # inside the silhouette, and just outside it

    def f(a, o, r):
        a = a / torch.linalg.vector_norm(a, dim=-1, keepdim=True)
        return lift_cylinder(uv, K0, a, o, r)

    a = torch.tensor([[0.05, 1.0, 0.02]] * 2, dtype=torch.float64, requires_grad=True)
    o = torch.tensor([[0.0, 0.0, 2.0]] * 2, dtype=torch.float64, requires_grad=True)
    r = torch.tensor([0.1, 0.1], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(f, (a, o, r))


def test_two_coplanar_touching_rectangles_merge():
    # two rectangles of one plane (tilted), touching along x = 0; a far wall behind
    n = np.array([0.0, -0.3, -1.0])
    n /= np.linalg.norm(n)
    d = 1.2
    left = (n, d, lambda x: (x[..., 0] > -0.35) & (x[..., 0] <= 0.0) & (np.abs(x[..., 1]) < 0.2), 0)
    right = (n, d, lambda x: (x[..., 0] > 0.0) & (x[..., 0] < 0.35) & (np.abs(x[..., 1]) < 0.2), 1)
    z, K, lab = _cast(120, 160, 150.0, [left, right, ((0, 0, -1.0), 3.0, None, 9)], noise=5e-4)
    res = segment(_frames(z, K))[0]
    sl, cl, _ = _best(res.labels, lab == 0)
    sr, cr, _ = _best(res.labels, lab == 1)
    assert sl == sr and cl > 0.85 and cr > 0.85


def test_bent_surface_is_not_one_plane():
    # two planes meeting at a 25 degree crease along x = 0
    a = math.radians(12.5)
    n1 = np.array([math.sin(a), 0, -math.cos(a)])
    n2 = np.array([-math.sin(a), 0, -math.cos(a)])
    p0 = np.array([0, 0, 1.5])
    pl1 = (n1, -n1 @ p0, lambda x: x[..., 0] <= 0, 0)
    pl2 = (n2, -n2 @ p0, lambda x: x[..., 0] > 0, 1)
    z, K, lab = _cast(120, 160, 150.0, [pl1, pl2], noise=5e-4)
    res = segment(_frames(z, K))[0]
    s1, c1, p1 = _best(res.labels, lab == 0)
    s2, c2, p2 = _best(res.labels, lab == 1)
    assert s1 != s2 and p1 > 0.9 and p2 > 0.9
    for s, n in ((s1, n1), (s2, n2)):
        assert _angle(res.by_id(s).params["normal"].numpy(), n) < 1.5


@pytest.mark.parametrize("resplit", [True, False])
def test_planes_mode_has_no_cylinders(resplit):
    z, K, lab = can_scene()
    res = segment(_frames(z, K), mode="planes", resplit=resplit)[0]
    assert all(s.cls != SurfaceClass.CYLINDER for s in res.segments)
    assert all(s.cls == SurfaceClass.PLANE for s in res.segments)
    if not resplit:  # the can is no plane: it stays unlabelled, not an "other" segment
        assert (res.labels[torch.from_numpy(lab == 1)] < 0).float().mean() > 0.9
    # (with the re-split, planar facets of the can within the noise may come out as planes)


@pytest.mark.parametrize("resplit", [True, False])
def test_planes_mode_finds_the_box_faces_and_only_planes(resplit):
    z, K, lab, truth = box_scene()
    full = segment(_frames(z, K))[0]
    res = segment(_frames(z, K), mode="planes", resplit=resplit)[0]
    assert all(s.cls == SurfaceClass.PLANE for s in res.segments)
    ids = {s.id for s in res.segments}
    assert set(torch.unique(res.labels).tolist()) - {-1} == ids  # every label is a returned plane
    for fid, (n, d) in truth.items():
        sid, cover, purity = _best(res.labels, lab == fid)
        assert cover > 0.85 and purity > 0.95, (fid, cover, purity)
        sg = res.by_id(sid)
        assert _angle(sg.params["normal"].numpy(), n) < 1.0 and abs(float(sg.params["d"]) - d) < 3e-3
        # the same faces as the full mode, to a few pixels
        fs, fc, _ = _best(full.labels, lab == fid)
        assert abs(cover - fc) < 0.02
    assert res.meta["params"]["mode"] == "planes"


# ----------------------------------------------------------------------- batch / determinism
def test_batch_equals_one_by_one_and_is_deterministic():
    z1, K1, _, _ = box_scene()
    z2, K2, _ = can_scene()
    fr = Frames.from_depth(torch.from_numpy(np.stack([z1, z2])), torch.from_numpy(np.stack([K1, K2])))
    both = segment(fr)
    one = [segment(fr[0])[0], segment(fr[1])[0]]
    again = segment(fr)
    for a, b, c in zip(both, one, again):
        assert torch.equal(a.labels, b.labels) and torch.equal(a.labels, c.labels)
        assert len(a.segments) == len(b.segments)
        for sa, sb in zip(a.segments, b.segments):
            assert sa.cls == sb.cls and sa.n_pixels == sb.n_pixels
            for k in sa.params:
                assert torch.allclose(sa.params[k], sb.params[k])


def test_accuracy_keys_reject_out_of_range_values():
    """The keys of the accuracy rounds (k_step, strip_var, strip_keep) name themselves in a
    ValueError when out of range."""
    z1, K1, _, _ = box_scene()
    one = Frames.from_depth(torch.from_numpy(z1)[None, None], torch.from_numpy(K1)[None])
    for k, v in (("k_step", -1.0), ("strip_var", -0.5), ("strip_keep", 0.0), ("strip_keep", 1.5), ("k_fit", -1.0), ("eiv_var", -2.0)):
        with pytest.raises(ValueError, match=k):
            segment(one, **{k: v})


def test_float64_and_gradients_flow_to_depth():
    z, K, lab, truth = box_scene(H=60, W=80, f=75.0)
    depth = torch.from_numpy(z.astype(np.float64))[None, None].requires_grad_(True)
    fr = Frames(depth=depth, K=torch.from_numpy(K.astype(np.float64))[None], valid=depth.detach() > 0)
    res = segment(fr, s_min=50)[0]
    planes = [s for s in res.segments if s.cls == SurfaceClass.PLANE]
    assert planes and planes[0].params["normal"].dtype == torch.float64
    loss = sum(s.params["d"] + s.params["normal"].sum() + s.centroid.sum() for s in planes)
    loss.backward()
    assert depth.grad is not None and torch.isfinite(depth.grad).all() and depth.grad.abs().sum() > 0


def test_plane_fit_gradcheck():
    from env3d_torch.segmentation.ransac import fit_plane_pca

    g = torch.Generator().manual_seed(0)
    pts = torch.rand(12, 3, generator=g, dtype=torch.float64)
    pts[:, 2] = 1.0 + 0.2 * pts[:, 0] - 0.1 * pts[:, 1] + 0.01 * torch.rand(12, generator=g, dtype=torch.float64)
    pts.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: torch.cat([fit_plane_pca(p)[0], fit_plane_pca(p)[1][None]]), (pts,))


def test_circle_refit_gradcheck():
    from env3d_torch.segmentation.ransac import fit_circle_kasa, refine_circle

    th = torch.linspace(0, 2.5, 15, dtype=torch.float64)
    xy = torch.stack([0.1 + 0.05 * th.cos(), -0.2 + 0.05 * th.sin()], -1)
    xy = xy + 1e-3 * torch.randn(xy.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    xy.requires_grad_(True)

    def f(p):
        c, r = fit_circle_kasa(p)
        c, r = refine_circle(p, c, r, iters=3)
        return torch.cat([c, r[None]])

    assert torch.autograd.gradcheck(f, (xy,))


# ---------------------------------------------------------------------------- bad input / empty
def test_bad_input_raises_naming_the_argument():
    z, K, _, _ = box_scene(H=32, W=40, f=40.0)
    fr = _frames(z, K)
    with pytest.raises(TypeError, match="frames"):
        segment(torch.zeros(1, 1, 8, 8))
    with pytest.raises(TypeError, match="bogus"):
        segment(fr, bogus=1)
    with pytest.raises(ValueError, match="alpha_th"):
        segment(fr, alpha_th=-0.1)
    with pytest.raises(ValueError, match="cell"):
        segment(fr, cell=1)
    with pytest.raises(TypeError, match="s_min"):
        segment(fr, s_min="many")
    with pytest.raises(ValueError, match="mode"):
        segment(fr, mode="spheres")
    with pytest.raises(TypeError, match="compile"):
        segment(fr, compile="yes")


@pytest.mark.parametrize("shape", [(1, 1, 48, 64), (2, 1, 31, 45)])
def test_empty_and_all_invalid_frames(shape):
    depth = torch.zeros(shape)
    K = torch.tensor([[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]]).expand(shape[0], 3, 3)
    out = segment(Frames.from_depth(depth, K))
    assert len(out) == shape[0]
    for r in out:
        assert r.segments == [] and bool((r.labels == -1).all())
    # NaN / inf depth becomes invalid at the boundary -> still empty
    bad = torch.full(shape, float("nan"))
    out = segment(Frames.from_depth(bad, K))
    assert all(r.segments == [] for r in out)


def test_tiny_image_and_single_valid_pixel():
    depth = torch.zeros(1, 1, 5, 7)
    depth[0, 0, 2, 3] = 1.0
    K = torch.tensor([[5.0, 0, 3], [0, 5.0, 2], [0, 0, 1]])
    r = segment(Frames.from_depth(depth, K))[0]
    assert r.segments == [] and r.labels.shape == (5, 7)


def test_colour_and_normals_outputs():
    z, K, lab, truth = box_scene()
    col = np.zeros((3,) + z.shape, np.float32)
    col[0] = 0.8  # reddish everything
    col[1] = 0.1
    col[2] = 0.1
    fr = Frames.from_depth(torch.from_numpy(z)[None], torch.from_numpy(K)[None], color=torch.from_numpy(col)[None])
    res = segment(fr, return_normals=True)[0]
    assert res.normals.shape == (3,) + z.shape
    c = res.segments[0].color
    assert c.shape == (3,) and float(c[0]) > 0.6 and float(c[1]) < 0.3


def test_config_file_matches_keywords():
    import pathlib

    yaml = pytest.importorskip("yaml")
    p = pathlib.Path(__file__).resolve().parents[1] / "configs" / "segmentation" / "default.yaml"
    cfg = yaml.safe_load(p.read_text())
    assert set(cfg) == set(DEFAULTS)
    assert all(cfg[k] == DEFAULTS[k] for k in cfg)


def test_lazy_export():
    assert env3d_torch.segment is segment


def test_parallel_agrees_with_sequential_reference():
    from env3d_torch.segmentation.reference import grg_reference
    from env3d_torch.eval import hoover_compare

    # a 60 degree crease and a far wall, small image (the reference is pure Python)
    a = math.radians(30)
    n1, n2 = np.array([math.sin(a), 0, -math.cos(a)]), np.array([-math.sin(a), 0, -math.cos(a)])
    p0 = np.array([0, 0, 1.2])
    inside = lambda x: (np.abs(x[..., 1]) < 0.25) & (np.abs(x[..., 0]) < 0.35)  # noqa: E731
    pl1 = (n1, -n1 @ p0, lambda x: (x[..., 0] <= 0) & inside(x), 0)
    pl2 = (n2, -n2 @ p0, lambda x: (x[..., 0] > 0) & inside(x), 1)
    z, K, lab = _cast(60, 80, 70.0, [pl1, pl2, ((0, 0, -1.0), 2.5, None, 2)], noise=3e-4)
    v, u = np.mgrid[0:60, 0:80].astype(np.float64)
    P = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    ref = grg_reference(P, z > 0, s_min=60)
    par = segment(_frames(z, K), s_min=60)[0].labels.numpy()
    gt = np.where(lab >= 0, lab + 10, 0)
    for seg in (ref, par):
        assert hoover_compare(gt, seg, T=0.7)["correct"] == 3
    # label agreement (Hoover of one against the other)
    agree = hoover_compare(np.where(ref >= 0, ref + 10, 0), par, T=0.7)
    assert agree["correct"] == agree["gt_regions"]


def test_thin_far_cylinder_at_kinect_noise_is_one_cylinder():
    # 3.5 cm radius at 1.75 m with 6.5 mm depth noise: flat within the noise for the block test and
    # too noisy for difference normals; the quadric (principal curvature) test must find it
    z, K, lab = _cast(480, 640, 525.0, planes=[((0, 0, -1.0), 2.6, None, 9)],
                      cylinders=[((0, 1.0, 0), (0.05, 0.0, 1.75), 0.035, -0.3, 0.3, 1)], noise=6.5e-3, seed=3)
    res = segment(_frames(z, K))[0]
    sid, cover, purity = _best(res.labels, lab == 1)
    assert cover > 0.8 and purity > 0.9, (cover, purity)
    sg = res.by_id(sid)
    assert sg.cls == SurfaceClass.CYLINDER
    assert abs(float(sg.params["radius"]) - 0.035) < 5e-3
    assert _angle(sg.params["axis"].numpy(), (0, 1, 0)) < 3.0
    wall = res.by_id(_best(res.labels, lab == 9)[0])
    assert wall.cls == SurfaceClass.PLANE


def test_quadric_test_curvatures():
    from env3d_torch.segmentation.classify import quadric_test

    g = torch.Generator().manual_seed(0)
    # group 0: cylinder patch (axis y, radius 0.1, +-17 deg), group 1: plane z = 1; both seen along z
    th = (torch.rand(3000, generator=g, dtype=torch.float64) - 0.5) * 0.6
    y = (torch.rand(3000, generator=g, dtype=torch.float64) - 0.5) * 0.2
    cyl = torch.stack([0.1 * torch.sin(th), y, 1.0 - 0.1 * torch.cos(th)])
    pl = torch.stack([(torch.rand(3000, generator=g, dtype=torch.float64) - 0.5) * 0.2, y, torch.ones(3000, dtype=torch.float64)])
    pts = torch.cat([cyl, pl], 1)
    cid = torch.cat([torch.zeros(3000, dtype=torch.long), torch.ones(3000, dtype=torch.long)])
    from env3d_torch.segmentation.grg import plane_from_moments
    from env3d_torch.segmentation.classify import _bin_moments

    pn, _, pmu, _ = plane_from_moments(*_bin_moments(cid, pts, 2))
    rss_p, rss_q, k, t = quadric_test(cid, pts, 2, pn, pmu)
    assert float(rss_q[0]) < 0.05 * float(rss_p[0])  # the quadric explains the cylinder patch
    assert abs(abs(float(k[0, 1])) - 10.0) < 0.5 and abs(float(k[0, 0])) < 0.2  # curvatures 1/r and 0
    assert _angle(t[0].numpy(), (0, 1, 0)) < 2.0  # zero-curvature direction = axis
    assert float(rss_p[1]) < 1e-20 and float(rss_q[1]) < 1e-20
    # the compiled test (CPU, no autograd: rings._quadric_test_kernel) and the tensor one (autograd
    # on) agree, the quadric's coefficients and tangent frames too
    out_c = quadric_test(cid, pts, 2, pn, pmu, coef=True)
    out_g = quadric_test(cid, pts.clone().requires_grad_(True), 2, pn, pmu, coef=True)
    for x, y in zip(out_c[:4] + out_c[4], out_g[:4] + out_g[4]):
        assert torch.allclose(x, y.detach(), rtol=1e-9, atol=1e-12)


def test_compiled_quadric_test_with_empty_groups():
    """rings._quadric_test_kernel solves a group without points once and reuses it: every output
    of a table with empty groups between, before and after filled ones is, bit for bit, what the
    kernel gives for each group on its own (a table of one group), and empty groups get the
    zero fit with the first tangent as their direction."""
    from env3d_torch.segmentation import rings as rk

    if not rk.available():
        pytest.skip("numba not importable")
    g = np.random.default_rng(4)
    R = 9
    filled = [1, 4, 5, 8]
    cid = np.repeat(np.array(filled), 300)
    pts = g.normal(size=(3, cid.size)) * [[0.2], [0.2], [0.01]] + [[0.0], [0.0], [1.5]]
    pts[2] += 0.5 * pts[0] ** 2 * (cid % 2)
    pn = g.normal(size=(R, 3))
    pn[:, 2] = -np.abs(pn[:, 2]) - 3.0
    pn /= np.linalg.norm(pn, axis=1, keepdims=True)
    pmu = g.normal(size=(R, 3)) * 0.01 + [0.0, 0.0, 1.5]
    for k in filled:
        pmu[k] = pts[:, cid == k].mean(1)
    out = rk._quadric_test_kernel(cid, np.ascontiguousarray(pts), pn, pmu, R)
    for k in range(R):
        m = cid == k
        one = rk._quadric_test_kernel(np.zeros(int(m.sum()), np.int64), np.ascontiguousarray(pts[:, m]), pn[k:k + 1].copy(),
                                      pmu[k:k + 1].copy(), 1)
        for a, b in zip(out, one):
            assert np.array_equal(a[k], b[0])
    empty = [k for k in range(R) if k not in filled]
    assert np.all(out[4][empty] == 0) and np.all(out[1][empty] == 0) and np.all(out[2][empty] == 0)
    assert np.allclose(np.abs((out[3][empty] * out[5][empty]).sum(1)), 1.0)
    assert np.all(out[1][filled] > 0)


# ------------------------------------------------------- boundary reclamation, RANSAC, strips
def _crease(noise=5e-4, half_deg=20.0, H=120, W=160, f=150.0):
    a = math.radians(half_deg)
    n1 = np.array([math.sin(a), 0, -math.cos(a)])
    n2 = np.array([-math.sin(a), 0, -math.cos(a)])
    p0 = np.array([0, 0, 1.5])
    z, K, lab = _cast(H, W, f, [(n1, -n1 @ p0, lambda x: x[..., 0] <= 0, 0), (n2, -n2 @ p0, lambda x: x[..., 0] > 0, 1)], noise=noise)
    return z, K, lab, (n1, -n1 @ p0), (n2, -n2 @ p0)


def _models_of(planes):
    from env3d_torch.segmentation.grg import _Models, PLANE

    m = _Models(torch.device("cpu"))
    f64 = lambda v: torch.as_tensor(v, dtype=torch.float64)  # noqa: E731
    for n, d in planes:
        m.add(PLANE, f64(n), f64(d), f64([0, 0, 1.5]), f64(0.0), f64(1000.0), f64([0, 0, 1500.0]), torch.eye(3, dtype=torch.float64), s=f64(5e-4))
    return m


def test_model_table_add_rows_equals_adding_one_by_one():
    """grg._Models.add_rows (a batch of rows of one type) gives the table and the ids that one
    add() per row gives, after rows added one by one before it (pending) and with one after it."""
    from env3d_torch.segmentation.grg import _Models, PLANE, CYL

    g = torch.Generator().manual_seed(3)
    r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    M = 5
    n, d, o, rr, m0, m1, m2, s = r(M, 3), r(M), r(M, 3), r(M), r(M).abs() * 100, r(M, 3), r(M, 3, 3), r(M).abs()
    a, b = _Models(torch.device("cpu")), _Models(torch.device("cpu"))
    first = [r(3), r(()), r(3), r(()), r(()), r(3), r(3, 3), r(())]
    for t in (a, b):
        t.add(CYL, *first[:7], s=first[7])
    ids_a = torch.tensor([a.add(PLANE, n[i], d[i], o[i], rr[i], m0[i], m1[i], m2[i], s=s[i]) for i in range(M)])
    ids_b = b.add_rows(PLANE, n, d, o, rr, m0, m1, m2, s)
    for t in (a, b):
        t.add(CYL, *first[:7], s=first[7])
    assert torch.equal(ids_a, ids_b) and ids_b.tolist() == [1, 2, 3, 4, 5] and len(a) == len(b) == 7
    for k in ("type", "n", "d", "o", "r", "m0", "m1", "m2", "s"):
        x, y = getattr(a, k), getattr(b, k)
        assert x.dtype == y.dtype and torch.equal(x, y), k


def test_reclaim_gives_a_border_band_back_to_its_face():
    from env3d_torch.segmentation.grg import _reclaim, GRGParams

    z, K, lab, pl1, pl2 = _crease()
    fr = _frames(z, K)
    P = (env3d_torch.unproject(fr) * fr.valid)[0]
    V = fr.valid[0, 0]
    L = torch.from_numpy(lab.astype(np.int64))
    truth = L.clone()
    cols = torch.arange(L.shape[1])
    band_b = (truth == 1) & (cols[None, :] < 85)  # 5 px of face 1 given to face 0
    band_u = (truth == 0) & (cols[None, :] < 8)  # a free band at the image border
    L[band_b] = 0
    L[band_u] = -1
    sig = torch.full_like(P[2], 5e-4)
    jump = torch.full_like(P[2], 0.05)
    out = _reclaim(L, P, V, _models_of([pl1, pl2]), sig, jump, GRGParams(), iters=8)
    ok = V & (truth >= 0)
    # exact ground truth: every pixel is back on its own face, except a 1-px ambiguity at the crease
    wrong = (out != truth) & ok
    assert int(wrong.sum()) <= L.shape[0], int(wrong.sum())
    assert float((out[band_u & V] == 0).double().mean()) > 0.95  # (3-sigma outliers stay free)
    assert float((out[band_b] == 1).double().mean()) > 0.95


def test_reclaim_never_moves_pixels_that_fit_no_neighbour():
    from env3d_torch.segmentation.grg import _reclaim, GRGParams

    z, K, lab, pl1, pl2 = _crease()
    fr = _frames(z, K)
    P = (env3d_torch.unproject(fr) * fr.valid)[0]
    L = torch.from_numpy(lab.astype(np.int64))
    far = (n_ := np.asarray(pl1[0]), pl1[1] + 0.2)  # a plane 20 cm away from face 0: fits nothing
    out = _reclaim(L.clone(), P, fr.valid[0, 0], _models_of([far, pl2]), torch.full_like(P[2], 5e-4), torch.full_like(P[2], 0.05),
                   GRGParams(), iters=8)
    assert bool((out[L == 1] == 1).all())  # face 1 keeps its pixels
    assert not bool((out[L == 0] == 1).any())  # face 0 is not eaten by face 1


def test_ransac_planes_split_a_crease_component_exactly():
    from env3d_torch.segmentation.classify import ransac_planes
    from env3d_torch.segmentation.grg import GRGParams

    z, K, lab, pl1, pl2 = _crease(half_deg=30.0)
    fr = _frames(z, K)
    P = (env3d_torch.unproject(fr) * fr.valid)[0]
    H, W = z.shape
    idx = torch.nonzero(fr.valid[0, 0].reshape(-1)).squeeze(1)
    sigf = torch.full((H * W,), 5e-4, dtype=torch.float64)
    out = ransac_planes(idx, P.reshape(3, -1), sigf, H, W, GRGParams(), torch.Generator().manual_seed(0))
    assert len(out) == 2
    labf = torch.from_numpy(lab.reshape(-1))
    for pix, (n, d, rms) in out:
        k = int(torch.mode(labf[pix]).values)
        nt, dt = (pl1, pl2)[k]
        assert float((labf[pix] == k).double().mean()) > 0.97
        assert pix.numel() > 0.9 * int((labf == k).sum())
        assert _angle(n.numpy(), nt) < 1.0 and abs(abs(float(d)) - abs(dt)) < 3e-3
        assert float(rms) < 1.5e-3


def test_parallel_faces_a_step_apart_stay_apart():
    # two parallel rectangles touching in the image, 12 mm apart in depth (a step, not a crease)
    n = np.array([0.0, 0.0, -1.0])
    left = (n, 1.2, lambda x: (x[..., 0] <= 0.0) & (np.abs(x[..., 1]) < 0.3), 0)
    right = (n, 1.212, lambda x: (x[..., 0] > 0.0) & (np.abs(x[..., 1]) < 0.3), 1)
    z, K, lab = _cast(120, 160, 150.0, [left, right, ((0, 0, -1.0), 3.0, None, 9)], noise=5e-4)
    res = segment(_frames(z, K))[0]
    s0, c0, p0 = _best(res.labels, lab == 0)
    s1, c1, p1 = _best(res.labels, lab == 1)
    assert s0 != s1 and min(c0, c1) > 0.85 and min(p0, p1) > 0.95


def test_wide_cylinder_at_low_noise_is_one_cylinder_not_strips():
    # a wide drum (r = 0.15 m) 1 m ahead: at low noise its blocks are planar strips along the axis
    # (the block stages give ~8 strips; the strip refinement joins them and the silhouettes)
    z, K, lab = _cast(240, 320, 300.0, planes=[((0, 0, -1.0), 2.2, None, 9)],
                      cylinders=[((0, 1.0, 0), (0.0, 0.0, 1.0), 0.15, -0.25, 0.25, 1)], noise=5e-4)
    res = segment(_frames(z, K))[0]
    sid, cover, purity = _best(res.labels, lab == 1)
    sg = res.by_id(sid)
    assert sg.cls == SurfaceClass.CYLINDER, [(s.cls, s.n_pixels) for s in res.segments]
    assert cover > 0.85 and purity > 0.95
    assert abs(float(sg.params["radius"]) - 0.15) < 5e-3
    assert _angle(sg.params["axis"].numpy(), (0, 1, 0)) < 2.0


def test_compiled_block_statistics_match_eager_and_give_the_same_segments():
    """The torch.compile fast path of the block statistics (frames >= 100k px) equals the eager
    formulas to float64 rounding, and segment() gives the same labels with it (a 640x480 box scene)."""
    from env3d_torch.camera import unproject
    from env3d_torch.segmentation.cells import cell_prefix

    z, K, _, _ = box_scene(H=480, W=640, f=600.0, noise=5e-4, seed=3)
    fr = _frames(z, K)
    P = (unproject(fr) * fr.valid).detach()
    a = cell_prefix(P, fr.valid, 10, compile=True)
    b = cell_prefix(P, fr.valid, 10, compile=False)
    assert torch.equal(a[0].ok, b[0].ok) and torch.equal(a[0].n, b[0].n)
    for x, y in ((a[0].mu, b[0].mu), (a[0].cov, b[0].cov), (a[0].lam, b[0].lam), (a[1], b[1]), (a[2], b[2])):
        assert x.dtype == torch.float64 and torch.allclose(x, y, rtol=1e-9, atol=1e-12 * float(y.abs().max()))
    ok = b[0].ok[0]
    assert float((a[0].normal[0][ok] * b[0].normal[0][ok]).sum(-1).abs().min()) > 1 - 1e-6
    la = segment(fr, compile=True)[0].labels
    lb = segment(fr, compile=False)[0].labels
    assert torch.equal(la, lb)


def test_ball_is_one_other_segment_not_planar_patches():
    """A ball (r = 8 cm at 1 m, Kinect-like noise) on a floor in front of a wall: doubly curved, so
    one "other" segment (the quadric explains it, its smaller curvature bends it far beyond the
    noise and no 3 planes explain it better), not cut into planar patches; floor and wall stay planes."""
    H, W, f = 240, 320, 260.0
    r, K = _rays(H, W, f)
    t = np.full((H, W), np.inf)
    lab = np.full((H, W), -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        for n, d, k in (((0.0, -1.0, 0.0), 0.35, 0), ((0.0, 0.0, -1.0), 1.8, 1)):  # floor y = 0.35, wall z = 1.8
            tt = -d / (r @ np.asarray(n))
            better = (tt > 0) & np.isfinite(tt) & (tt < t)
            t, lab = np.where(better, tt, t), np.where(better, k, lab)
        c, rad = np.array([0.0, 0.27, 1.0]), 0.08
        b = r @ c
        disc = b * b - (r * r).sum(-1) * (c @ c - rad * rad)
        tt = (b - np.sqrt(np.maximum(disc, 0))) / (r * r).sum(-1)
        better = (disc > 0) & (tt > 0) & (tt < t)
        t, lab = np.where(better, tt, t), np.where(better, 2, lab)
    z = t * r[..., 2]
    z = z + np.random.default_rng(0).normal(size=z.shape) * 1.425e-3 * z * z
    res = segment(_frames(z.astype(np.float32), K))[0]
    L = res.labels.numpy()
    ball = lab == 2
    ids, cnt = np.unique(L[ball & (L >= 0)], return_counts=True)
    s = int(ids[cnt.argmax()])
    assert cnt.max() >= 0.8 * ball.sum() and ((L == s) & ball).sum() >= 0.9 * (L == s).sum()
    assert res.by_id(s).cls == SurfaceClass.OTHER
    planes_on_ball = [i for i, c_ in zip(ids, cnt) if res.by_id(int(i)).cls == SurfaceClass.PLANE and c_ > 0.1 * ball.sum()]
    assert not planes_on_ball
    for k in (0, 1):
        i, c_ = np.unique(L[lab == k], return_counts=True)
        assert res.by_id(int(i[c_.argmax()])).cls == SurfaceClass.PLANE and c_.max() > 0.9 * (lab == k).sum()


def test_compile_tiering_keeps_one_off_calls_eager(monkeypatch):
    """compile=None without the numba kernels: the first COMPILE_AFTER - 1 frames of one size run
    eager (no compile for a one-off call), the COMPILE_AFTER-th compiles; compile=False never does.
    With numba on the CPU, compile=None never compiles (the numba block statistics)."""
    from env3d_torch import _compile
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.cells import COMPILE_AFTER

    if rk.available():
        z, K, _, _ = box_scene(H=330, W=400, f=400.0, noise=5e-4, seed=5)  # 132k px: a size no other test uses
        fr = _frames(z, K)
        for _ in range(COMPILE_AFTER + 1):
            segment(fr)
        assert not [k for k in _compile._CACHE if k[0] == "grg_cells" and k[1][:2] == (330, 400)]
    monkeypatch.setattr(rk, "available", lambda: False)

    z, K, _, _ = box_scene(H=320, W=400, f=400.0, noise=5e-4, seed=5)  # 128k px: a size no other test uses
    fr = _frames(z, K)
    key = lambda: [k for k in _compile._CACHE if k[0] == "grg_cells" and k[1][:2] == (320, 400)]  # noqa: E731
    for _ in range(COMPILE_AFTER + 1):
        segment(fr, compile=False)
    assert not key()
    ref = segment(fr, compile=False)[0].labels
    for i in range(COMPILE_AFTER):
        lab = segment(fr)[0].labels
        assert bool(key()) == (i == COMPILE_AFTER - 1 and _compile.compile_enabled())
        assert float((lab == ref).double().mean()) > 0.999


def test_reclaim_carves_a_face_hidden_in_a_neighbour_segment():
    """A steep face between two frontal ones, all its pixels held by one frontal segment (no model of
    its own): the reclamation's carving gives it a plane segment of its own; the frontal faces keep
    theirs."""
    from env3d_torch.segmentation.grg import _reclaim, GRGParams

    t = math.radians(60.0)
    n_s = np.array([-math.sin(t), 0, -math.cos(t)])  # the steep strip through the line x = 0, z = 1.5
    p0 = np.array([0.0, 0.0, 1.5])
    x1 = 0.15
    z2 = 1.5 + x1 * math.tan(t)
    planes = [((0, 0, -1.0), 1.5, lambda x: x[..., 0] <= 0, 0), (n_s, float(-n_s @ p0), lambda x: (x[..., 0] > 0) & (x[..., 0] <= x1), 1),
              ((0, 0, -1.0), z2, lambda x: x[..., 0] > x1, 2)]
    z, K, lab = _cast(120, 160, 150.0, planes, noise=5e-4)
    fr = _frames(z, K)
    P = (env3d_torch.unproject(fr) * fr.valid)[0]
    V = fr.valid[0, 0]
    truth = torch.from_numpy(lab.astype(np.int64))
    L = truth.clone()
    L[truth == 1] = 0  # the strip is held by face 0
    L[truth == 2] = 1
    models = _models_of([((0, 0, -1.0), 1.5), ((0, 0, -1.0), z2)])
    sig = torch.full_like(P[2], 5e-4)
    jump = torch.full_like(P[2], 1.0)
    noise = lambda zz: torch.full_like(zz, 5e-4)  # noqa: E731
    out = _reclaim(L, P, V, models, sig, jump, GRGParams(), iters=8, refits=2, carve=(noise, 150.0, 4))
    strip = (truth == 1) & V
    assert len(models) >= 3
    ids, cnt = torch.unique(out[strip], return_counts=True)
    s_id = int(ids[cnt.argmax()])
    assert s_id >= 2 and float(cnt.max()) / float(strip.sum()) > 0.9  # one new segment holds the strip
    assert float((out[(truth != 1) & V] == s_id).double().mean()) < 0.01  # ... and little else
    assert abs(float(models.n[s_id] @ torch.as_tensor(n_s))) > math.cos(math.radians(3.0))  # on the strip's plane
    assert float((out[(truth == 2) & V] == 1).double().mean()) > 0.95
    # without carving the strip stays with face 0 or free
    L2 = _reclaim(L, P, V, _models_of([((0, 0, -1.0), 1.5), ((0, 0, -1.0), z2)]), sig, jump, GRGParams(), iters=8, refits=2)
    assert not bool((L2[strip] >= 2).any())


def test_reclaim_crease_band_follows_the_side_of_the_crease():
    """A 3-px band of face 1 held by face 0, whose plane has a wide tolerance (large RMS): the band's
    pixels fit both planes, the scores favour the wide one; with the probe the side of the crease
    (as seen from inside each face) gives them back to face 1."""
    from env3d_torch.segmentation.grg import _reclaim, GRGParams

    z, K, lab, pl1, pl2 = _crease()
    fr = _frames(z, K)
    P = (env3d_torch.unproject(fr) * fr.valid)[0]
    V = fr.valid[0, 0]
    truth = torch.from_numpy(lab.astype(np.int64))
    cols = torch.arange(truth.shape[1])
    first = int(cols[(truth == 1).any(0)].min())
    band = (truth == 1) & (cols[None, :] < first + 3) & V
    L = truth.clone()
    L[band] = 0
    sig = torch.full_like(P[2], 5e-4)
    jump = torch.full_like(P[2], 0.05)

    def models():
        m = _models_of([pl1, pl2])
        m.s[0] = 5e-3  # face 0: a wide tolerance
        return m

    plain = _reclaim(L, P, V, models(), sig, jump, GRGParams(), iters=8, refits=0)
    side = _reclaim(L, P, V, models(), sig, jump, GRGParams(), iters=8, refits=0, probe=6)
    back_plain = float((plain[band] == 1).double().mean())
    back_side = float((side[band] == 1).double().mean())
    assert back_side > 0.95, back_side
    assert back_side > back_plain, (back_plain, back_side)
    assert float((side[(truth == 0) & V] == 0).double().mean()) > 0.99  # face 0 keeps its own pixels



def _crease_points(seed: int, noise: float = 2e-3):
    """The noisy crease as points: ``P (3,H,W)``, ``V (H,W)``, the GT labels ``(H,W)`` int64, the two
    planes and a seeded generator (the compiled-kernel tests' common scene)."""
    z, K, lab, pl1, pl2 = _crease(noise=noise)
    fr = _frames(z, K)
    P = (env3d_torch.unproject(fr) * fr.valid)[0]
    return P, fr.valid[0, 0].clone(), torch.from_numpy(lab.astype(np.int64)), pl1, pl2, torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("probe", [0, 4])
def test_compiled_rings_and_front_equal_the_numpy_ones(probe):
    """The numba rings / front of the reclamation (segmentation/rings.py) are the NumPy ones
    (grg._rings_np / grg._reclaim_front) compiled: the same labels, change log and front, on a
    crease with a shifted, noisy border, free pixels, a fixed segment and depth jumps."""
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.grg import _rings_np, _reclaim_front

    if not rk.available():
        pytest.skip("numba not importable")
    P, V, L0, pl1, pl2, g = _crease_points(3)
    H, W = V.shape
    cols = torch.arange(W)
    L0[(L0 == 1) & (cols[None, :] < 86)] = 0  # a band of face 1 held by face 0
    L0[torch.rand(H, W, generator=g) < 0.05] = -1  # scattered free pixels
    L0[:20, :20] = 2  # a fixed (cylinder-like) segment
    m = _models_of([pl1, pl2, ((0, 0, -1.0), 1.0)])
    R = len(m)
    fixed = torch.tensor([False, False, True])
    take = torch.tensor([True, True, False])
    tk = torch.cat([take, torch.zeros(1, dtype=torch.bool)])
    mv = torch.cat([~fixed, torch.ones(1, dtype=torch.bool)])
    Pf, Vf = P.reshape(3, -1), V.reshape(-1)
    sig = (torch.full((H * W,), 2e-3) * (1 + torch.rand(H * W, generator=g))).float()
    jump = torch.full((H * W,), 0.05)
    jump[torch.rand(H * W, generator=g) < 0.02] = 1e-6  # some depth jumps
    mn, md = m.n.float(), m.d.float()
    ms = (3.0 * m.s).float()
    fa = _reclaim_front(L0.reshape(-1).clone(), H, W, tk, mv, R, Vf)
    fb = rk.front_numba(L0.reshape(-1).clone(), H, W, tk, mv, R, Vf)
    assert fa.numel() > 100 and torch.equal(fa, fb)
    La, Lb = L0.reshape(-1).clone(), L0.reshape(-1).clone()
    loga, logb = [], []
    na = _rings_np(La, fa, Pf, Vf, sig, jump, fixed, tk, mn, md, ms, 3.0, 8, H, W, R, loga, probe)
    nb = rk.rings_numba(Lb, fb, Pf, Vf, sig, jump, fixed, tk, mn, md, ms, 3.0, 8, H, W, R, logb, probe)
    assert na == nb and na > 100
    assert torch.equal(La, Lb)
    for xa, xb in zip((torch.cat(x) for x in zip(*loga)), logb[0]):
        assert torch.equal(xa, xb)
    assert bool((Lb.view(H, W)[:20, :20] == 2).all())  # the fixed segment keeps its pixels


def test_compiled_fill_equals_the_torch_fill(monkeypatch):
    """segmentation/rings.fill_numba is grg._fill compiled: the same labels on a crease with free
    bands, a cylinder model, an "other" model and depth jumps."""
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.grg import _fill, GRGParams, CYL, OTHER

    if not rk.available():
        pytest.skip("numba not importable")
    P, V, L, pl1, pl2, g = _crease_points(5)
    H, W = V.shape
    cols = torch.arange(W)
    L[((cols[None, :] > 70) & (cols[None, :] < 90)).expand(H, W)] = -1  # a free band across the crease
    L[torch.rand(H, W, generator=g) < 0.1] = -1
    L[:15, :15] = 2
    L[-15:, -15:] = 3
    m = _models_of([pl1, pl2, ((0, 0, -1.0), 1.0), ((0, 0, -1.0), 1.0)])
    f64 = lambda v: torch.as_tensor(v, dtype=torch.float64)  # noqa: E731
    m.type[2], m.type[3] = CYL, OTHER
    m.n[2], m.o[2], m.r[2] = f64([0, 1.0, 0]), f64([-0.3, 0, 1.6]), f64(0.2)
    sig = (torch.full((H, W), 2e-3) * (1 + torch.rand(H, W, generator=g))).float()
    jump = torch.full((H, W), 0.05)
    jump[torch.rand(H, W, generator=g) < 0.02] = 1e-6
    prm = GRGParams()
    b = rk.fill_numba(L, P, V, m, sig, jump, prm)
    monkeypatch.setattr(rk, "available", lambda: False)  # _fill's torch rings
    a = _fill(L, P, V, m, sig, jump, prm)
    assert int((a != L).sum()) > 500
    assert torch.equal(a, b)


def test_compiled_circle_and_cylinder_fits_equal_the_torch_ones():
    """segmentation/fits_jit.py: the RANSAC circle (same draws) and the cylinder Gauss-Newton
    refit agree with the torch versions (taken with autograd on) to float rounding, and are exact
    on noise-free data."""
    from env3d_torch.segmentation import fits_jit
    from env3d_torch.segmentation.ransac import ransac_circle
    from env3d_torch.segmentation.classify import refine_cylinder

    if not fits_jit.available():
        pytest.skip("numba not importable")
    g = torch.Generator().manual_seed(0)
    t = torch.rand(600, generator=g, dtype=torch.float64) * 3.0
    xy = torch.stack([0.3 + 0.05 * torch.cos(t), -0.2 + 0.05 * torch.sin(t)], 1)
    xy = xy + 5e-4 * torch.randn(xy.shape, generator=g, dtype=torch.float64)
    xy[:60] += 0.02  # outliers
    c1, r1, i1 = ransac_circle(xy, 1e-3, generator=torch.Generator().manual_seed(4))
    c2, r2, i2 = ransac_circle(xy.clone().requires_grad_(True), 1e-3, generator=torch.Generator().manual_seed(4))
    assert torch.allclose(c1, c2.detach(), atol=1e-12) and abs(float(r1) - float(r2.detach())) < 1e-12 and torch.equal(i1, i2)
    assert abs(float(r1) - 0.05) < 5e-4 and float((c1 - torch.tensor([0.3, -0.2], dtype=torch.float64)).norm()) < 5e-4
    # a cylinder: axis y, radius 4 cm, from a slightly wrong start
    h = torch.rand(2000, generator=g, dtype=torch.float64) - 0.5
    ang = torch.rand(2000, generator=g, dtype=torch.float64) * 2.0
    pts = torch.stack([0.1 + 0.04 * torch.cos(ang), h, 1.2 + 0.04 * torch.sin(ang)], 1)
    pts = pts + 3e-4 * torch.randn(pts.shape, generator=g, dtype=torch.float64)
    a0 = torch.tensor([0.05, 1.0, 0.03], dtype=torch.float64)
    a0 = a0 / a0.norm()
    o0 = torch.tensor([0.105, 0.0, 1.195], dtype=torch.float64)
    r0 = torch.tensor(0.045, dtype=torch.float64)
    a1, o1, rr1 = refine_cylinder(pts, a0, o0, r0)
    a2, o2, rr2 = refine_cylinder(pts.clone().requires_grad_(True), a0, o0, r0)
    assert torch.allclose(a1, a2.detach(), atol=1e-10) and torch.allclose(o1, o2.detach(), atol=1e-10)
    assert abs(float(rr1) - float(rr2.detach())) < 1e-10
    assert abs(float(rr1) - 0.04) < 2e-4 and float(a1[1].abs()) > math.cos(math.radians(0.5))


def test_compiled_quadric_residual_and_noise_test_equal_the_tensor_ones(monkeypatch):
    """classify.quadric_residual and classify._fits_within_noise compiled (fits_jit) against their
    tensor paths: the same residuals to float rounding on a noisy paraboloid patch (and zero
    noise-free residuals of its own quadric), the same verdicts on the share and RMS tests (passing,
    too few within the noise, RMS too large, ``n_min``), float32 and float64 noise bounds."""
    from env3d_torch.segmentation import fits_jit
    from env3d_torch.segmentation.classify import quadric_residual, _fits_within_noise
    from env3d_torch.segmentation.grg import GRGParams

    if not fits_jit.available():
        pytest.skip("numba not importable")
    g = torch.Generator().manual_seed(8)
    n = 4000
    uv = (torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5) * 0.3
    sol = torch.tensor([2.0, 0.5, 1.5, 0.01, -0.02, 0.003], dtype=torch.float64)
    e1 = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    e2 = torch.tensor([0.0, 0.8, 0.6], dtype=torch.float64)
    nn = torch.linalg.cross(e1, e2)
    mu = torch.tensor([0.1, 0.2, 1.6], dtype=torch.float64)
    u, v = uv[:, 0], uv[:, 1]
    w = sol[0] * u * u + sol[1] * u * v + sol[2] * v * v + sol[3] * u + sol[4] * v + sol[5]
    exact = mu + u[:, None] * e1 + v[:, None] * e2 + w[:, None] * nn
    pts = exact + 1e-3 * torch.randn(exact.shape, generator=g, dtype=torch.float64)
    assert float(quadric_residual(exact, sol, e1, e2, nn, mu).max()) < 1e-12
    r_c = quadric_residual(pts, sol, e1, e2, nn, mu)
    monkeypatch.setattr(fits_jit, "available", lambda: False)
    r_t = quadric_residual(pts, sol, e1, e2, nn, mu)
    monkeypatch.undo()
    assert torch.allclose(r_c, r_t, rtol=0, atol=1e-14)
    prm = GRGParams()
    for sig_v, s_med, n_min, want in ((1e-3, 1e-3, 0, True), (2e-4, 1e-3, 0, False), (1e-3, 2e-4, 0, False), (1e-3, 1e-3, n + 1, False)):
        for dt in (torch.float32, torch.float64):
            sig = torch.full((n,), sig_v, dtype=dt)
            got = _fits_within_noise(r_t, sig, s_med, prm, n_min)
            monkeypatch.setattr(fits_jit, "available", lambda: False)
            ref = _fits_within_noise(r_t, sig, s_med, prm, n_min)
            monkeypatch.undo()
            assert got == ref == want


@pytest.mark.parametrize("share", [0.05, 0.6])
def test_compiled_free_components_equal_the_opencv_path(share, monkeypatch):
    """classify._free_components in one compiled pass over the valid pixels
    (rings._free_components_kernel) against OpenCV's labels and the tensor code (the path without
    numba): the same component image, numbering, areas, boxes, big components, pixels, points,
    noise bounds and moments, on random labels, holes, depth jumps and valid masks of 5 % (the
    second curved pass) and 60 % of the pixels."""
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.classify import _free_components
    from env3d_torch.segmentation.grg import GRGParams

    if not rk.available():
        pytest.skip("numba not importable")
    g = torch.Generator().manual_seed(4)
    H, W = 90, 120
    z = 1.0 + 0.5 * (torch.rand(H, W, generator=g) > 0.97).float() + 0.001 * torch.rand(H, W, generator=g)
    P = torch.stack([torch.rand(H, W, generator=g), torch.rand(H, W, generator=g), z])
    L = torch.where(torch.rand(H, W, generator=g) < 0.3, torch.randint(0, 5, (H, W), generator=g), torch.full((H, W), -1))
    blobs = torch.nn.functional.max_pool2d((torch.rand(1, 1, H, W, generator=g) < share / 6).float(), 7, 1, 3)[0, 0] > 0
    V = blobs if share < 0.1 else torch.rand(H, W, generator=g) < share
    sig = torch.full((H, W), 2e-3)
    jump = torch.full((H, W), 0.05)
    prm = GRGParams(s_min_plane=20)
    a = _free_components(L, P, V, sig, jump, prm)
    monkeypatch.setattr(rk, "available", lambda: False)
    b = _free_components(L, P, V, sig, jump, prm)
    monkeypatch.undo()
    assert (a is None) == (b is None) and a is not None
    assert np.array_equal(a[1], b[1]) and int(a[1].max()) > 3
    assert np.array_equal(a[2][1:], b[2][1:])
    for x, y in zip(a[3:], b[3:]):
        assert torch.equal(x, y)


def test_label_sizes_and_relabel_equal_the_shifted_table_code(monkeypatch):
    """cells.label_sizes and cells.relabel (compiled, no shifted copy) against the ``bincount`` of
    ``L + 1`` and ``lut_take([-1, table], L + 1)`` and against their own fallbacks without numba: the same
    int64 values on random label images with free pixels, labels beyond ``R`` left out of the
    sizes, tables with ``-1`` entries, a 1-D and an empty image; a label beyond the table is an
    IndexError on both paths."""
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.cells import label_sizes, relabel, lut_take

    g = torch.Generator().manual_seed(11)
    imgs = [torch.randint(-1, 9, (37, 53), generator=g), torch.randint(-1, 4, (101,), generator=g),
            torch.full((4, 5), -1, dtype=torch.long), torch.zeros((0, 3), dtype=torch.long)]
    tabs = [torch.randint(-1, 20, (9,), generator=g), torch.arange(9).flip(0)]

    def run():
        out = []
        for L in imgs:
            for R in (9, 5):
                out.append(label_sizes(L, R))
            for t in tabs:
                out.append(relabel(L, t))
        return out

    got = run()
    want = []
    for L in imgs:
        for R in (9, 5):
            want.append(torch.from_numpy(np.bincount((L + 1).reshape(-1).numpy(), minlength=R + 1)[1:R + 1]))
        for t in tabs:
            want.append(lut_take(torch.cat([torch.tensor([-1]), t]), L + 1))
    monkeypatch.setattr(rk, "available", lambda: False)
    fb = run()
    for a, b, c in zip(got, want, fb):
        assert a.dtype == b.dtype == c.dtype == torch.int64 and a.shape == b.shape == c.shape
        assert torch.equal(a, b) and torch.equal(c, b)
    monkeypatch.undo()
    for avail in (True, False):
        monkeypatch.setattr(rk, "available", lambda v=avail: v and rk._njit is not None)
        with pytest.raises(IndexError):
            relabel(torch.tensor([0, 3, 9]), tabs[0])


def test_pixels_in_equals_the_table_lookup(monkeypatch):
    """cells.pixels_in compiled against ``flat_nonzero(lut_take(...))``: the same ascending pixels of
    the labels in the table, on a label image with unlabelled pixels (table index 0), and none."""
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.cells import pixels_in, flat_nonzero, lut_take

    g = torch.Generator().manual_seed(1)
    lab = torch.randint(0, 40, (60, 80), generator=g)
    for ids in ([3, 7, 0], [], list(range(40))):
        lut = torch.zeros(40, dtype=torch.bool)
        lut[ids] = True
        got = pixels_in(lut, lab)
        want = flat_nonzero(lut_take(lut, lab))
        assert torch.equal(got, want) and got.dtype == torch.int64
        assert torch.equal(got, torch.nonzero(torch.isin(lab.reshape(-1), torch.tensor(ids, dtype=torch.long))).squeeze(1))
    monkeypatch.setattr(rk, "available", lambda: False)
    assert torch.equal(pixels_in(lut, lab), want)


def test_compiled_arc_span_equals_angular_coverage():
    """classify._arc_span compiled (fits_jit._arc_span_kernel) against
    primitives.cylinder.angular_coverage with the same trim: the same span to float rounding about
    axes along a coordinate axis (tied helper axes), tilted and not of unit length, for arcs of a
    few degrees up to a full turn and 2 points; the span of a known arc is its angle less the trim."""
    from env3d_torch.segmentation import fits_jit
    from env3d_torch.segmentation.classify import _arc_span
    from env3d_torch.primitives.cylinder import angular_coverage
    from env3d_torch.primitives.plane import tangent_basis

    if not fits_jit.available():
        pytest.skip("numba not importable")
    g = torch.Generator().manual_seed(2)
    o = torch.tensor([0.2, -0.1, 1.4], dtype=torch.float64)
    for ax in ([0.0, 1.0, 0.0], [0.0, 0.0, 3.0], [0.3, 0.9, -0.2], [1.0, 1.0, 1.0]):
        a = torch.tensor(ax, dtype=torch.float64)
        B = tangent_basis(a / a.norm())
        for span, n in ((0.1, 500), (1.5, 2000), (2 * math.pi, 3000), (1.0, 2)):
            t = (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * span
            h = torch.rand(n, generator=g, dtype=torch.float64)
            pts = o + 0.05 * (torch.cos(t)[:, None] * B[:, 0] + torch.sin(t)[:, None] * B[:, 1]) + h[:, None] * a
            want = float(angular_coverage(pts, a, o, trim=0.02))
            got = _arc_span(pts, a, o, 0.02)
            assert abs(got - want) < 1e-12
            if span < 3 and n > 2:
                assert abs(got - 0.96 * span) < 0.05 * span


@pytest.mark.parametrize("n", [300, 5000])
def test_compiled_cylinder_fit_equals_the_tensor_one(n, monkeypatch):
    """classify.fit_cylinder compiled (fits_jit._fit_cylinder_kernel, taken with ``inliers=False``)
    against its tensor path: the same axis, origin and radius to float rounding from the same
    generator, which is left in the same state (the later fits draw the same numbers); about a
    given (not unit) axis and about the axis of the normals; the fit is the true can."""
    from env3d_torch.segmentation import fits_jit
    from env3d_torch.segmentation.classify import fit_cylinder

    if not fits_jit.available():
        pytest.skip("numba not importable")
    g = torch.Generator().manual_seed(9)
    ang = math.pi / 2 + (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * 2.0
    h = torch.rand(n, generator=g, dtype=torch.float64) - 0.5
    radial = torch.stack([torch.cos(ang), torch.zeros(n, dtype=torch.float64), -torch.sin(ang)], 1)
    pts = torch.tensor([0.1, 0.0, 1.5], dtype=torch.float64) + 0.04 * radial + h[:, None] * torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    pts = pts + 5e-4 * torch.randn(pts.shape, generator=g, dtype=torch.float64)
    nrm = radial + 0.02 * torch.randn(radial.shape, generator=g, dtype=torch.float64)
    for normals, axis in ((None, torch.tensor([0.001, 2.0, -0.0005], dtype=torch.float64)), (nrm, None)):
        g1, g2 = torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)
        a1, o1, r1, i1 = fit_cylinder(pts, normals, 1e-3, generator=g1, axis=axis, inliers=False)
        monkeypatch.setattr(fits_jit, "available", lambda: False)
        a2, o2, r2, _ = fit_cylinder(pts, normals, 1e-3, generator=g2, axis=axis, inliers=False)
        monkeypatch.undo()
        assert i1 is None
        assert torch.allclose(a1, a2, atol=1e-12) and torch.allclose(o1, o2, atol=1e-10) and abs(float(r1 - r2)) < 1e-10
        assert torch.equal(torch.randint(0, 1000, (5,), generator=g1), torch.randint(0, 1000, (5,), generator=g2))
        assert abs(float(r1) - 0.04) < 1e-3 and abs(float(a1[1])) > math.cos(math.radians(2.0))  # before the refit
        w = (o1 - torch.tensor([0.1, 0.0, 1.5], dtype=torch.float64)) * torch.tensor([1.0, 0.0, 1.0], dtype=torch.float64)
        assert float(w.norm()) < 2e-3


@pytest.mark.parametrize("silhouette", [False, True])
def test_compiled_cylinder_test_equals_the_tensor_one(silhouette, monkeypatch):
    """classify._cylinder_explains_rms compiled (fits_jit._cylinder_explains_kernel) against its
    tensor path: the same verdict and the RMS of all distances (the tensor formula) to float
    rounding, on a noisy can seen from the camera (explained), the same can seen from behind (its
    radial directions face away), a wrong radius, too few points within the noise and a radius
    outside the plausible range; float32 noise bounds as the stage passes them."""
    from env3d_torch.segmentation import fits_jit
    from env3d_torch.segmentation.classify import _cylinder_explains_rms, _cyl_residual
    from env3d_torch.segmentation.grg import GRGParams

    if not fits_jit.available():
        pytest.skip("numba not importable")
    g = torch.Generator().manual_seed(5)
    n = 3000
    ang = math.pi / 2 + (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * 2.4  # the front, facing the camera at z<0
    h = torch.rand(n, generator=g, dtype=torch.float64) - 0.5
    r0 = 0.05
    front = torch.stack([0.1 + r0 * torch.cos(ang), h, 1.5 - r0 * torch.sin(ang)], 1)
    front = front + 1e-3 * torch.randn(front.shape, generator=g, dtype=torch.float64)
    back = front * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64) + torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)
    a = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    o = torch.tensor([0.1, 0.0, 1.5], dtype=torch.float64)
    sig = torch.full((n,), 1e-3, dtype=torch.float32)
    prm = GRGParams()
    cases = [(front, r0, True), (back, r0, False), (front, r0 + 0.01, False), (front[:100], r0, False), (front, 5.0, False)]
    for pk, r, want in cases:
        rt = torch.tensor(r, dtype=torch.float64)
        ok_c, rms_c = _cylinder_explains_rms(pk, a, o, rt, sig[: pk.shape[0]], 1e-3, prm, silhouette=silhouette)
        monkeypatch.setattr(fits_jit, "available", lambda: False)
        ok_t, _ = _cylinder_explains_rms(pk, a, o, rt, sig[: pk.shape[0]], 1e-3, prm, silhouette=silhouette)
        monkeypatch.undo()
        assert ok_c == ok_t
        if not (silhouette and pk is back):  # seen from behind, the silhouette rule may accept the rim
            assert ok_c == want
        if r < 1.0:
            assert abs(rms_c - float(_cyl_residual(pk, a, o, rt).pow(2).mean().sqrt())) < 1e-12
        else:
            assert rms_c is None


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_ransac_planes_equal_the_torch_ones(dtype, monkeypatch):
    """classify._ransac_planes_np (the compiled rounds of fits_jit.py) against the tensor code of
    ransac_planes: the same draws give the same planes (pixels, n, d, rms) on a staircase of three
    noisy faces with outliers, in both point dtypes, also with ``need`` / ``budget`` stops; the
    planes are the true faces."""
    from env3d_torch.segmentation import fits_jit
    from env3d_torch.segmentation.classify import ransac_planes
    from env3d_torch.segmentation.grg import GRGParams

    if not fits_jit.available():
        pytest.skip("numba not importable")
    H, W, f = 90, 120, 300.0
    g = torch.Generator().manual_seed(3)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    x, y = (u - W / 2) / f, (v - H / 2) / f
    faces = [((0.0, 0.0, -1.0), 1.2), ((0.3, 0.0, -1.0), 1.35), ((-0.2, 0.25, -1.0), 1.1)]
    z = torch.zeros(H, W, dtype=torch.float64)
    for k, (nv, dd) in enumerate(faces):  # vertical bands; on the ray r = (x, y, 1): n.r z + d = 0
        n = torch.tensor(nv, dtype=torch.float64)
        n = n / n.norm()
        band = (u >= k * W // 3) & (u < (k + 1) * W // 3)
        z = torch.where(band, dd / -(n[0] * x + n[1] * y + n[2]), z)
    z = z * (1 + 1e-3 * torch.randn(H, W, generator=g, dtype=torch.float64))
    z[torch.rand(H, W, generator=g) < 0.03] *= 1.1  # outliers
    Pf = torch.stack([x * z, y * z, z]).reshape(3, -1).to(dtype)
    sigf = torch.full((H * W,), 2e-3, dtype=torch.float64)
    idx = torch.arange(H * W)
    prm = GRGParams()
    for kw in ({}, {"need": H * W}, {"budget": [2]}, {"n_hyp": 64, "n_score": 512}):
        kw_a = {k: (list(v) if k == "budget" else v) for k, v in kw.items()}
        a = ransac_planes(idx, Pf, sigf, H, W, prm, torch.Generator().manual_seed(7), **kw_a)
        monkeypatch.setattr(fits_jit, "available", lambda: False)
        b = ransac_planes(idx, Pf, sigf, H, W, prm, torch.Generator().manual_seed(7), **kw)
        monkeypatch.undo()
        assert len(a) == len(b) >= (2 if "budget" in kw else 3)
        for (pa, (na, da, ra)), (pb, (nb, db, rb)) in zip(a, b):
            assert torch.equal(pa, pb)
            assert torch.allclose(na, nb, atol=1e-9) and abs(float(da - db)) < 1e-9 and abs(float(ra - rb)) < 1e-9
    # the planes found are the three faces (n towards the camera, n.x + d = 0)
    for nv, dd in faces:
        n = torch.tensor(nv, dtype=torch.float64)
        n = n / n.norm()
        assert any(float(nf @ n) > math.cos(math.radians(2.0)) and abs(float(df) - dd) < 0.02 for _, (nf, df, _) in a)
    # moments=True: the same planes, each with the moment sums of its pixels' points (both paths)
    for numba_path in (True, False):
        if not numba_path:
            monkeypatch.setattr(fits_jit, "available", lambda: False)
        c = ransac_planes(idx, Pf, sigf, H, W, prm, torch.Generator().manual_seed(7), moments=True)
        monkeypatch.undo()
        assert len(c) == len(a)
        for (pc, prc, (m0, m1, m2, cen)), (pa, pra) in zip(c, a):
            assert torch.equal(pc, pa) and all(torch.allclose(x, y, atol=1e-9) for x, y in zip(prc, pra))
            q = Pf[:, pc].T.to(torch.float64)
            assert m0.dtype == m1.dtype == m2.dtype == cen.dtype == torch.float64
            assert float(m0) == q.shape[0] and m1.shape == (3,) and m2.shape == (3, 3)
            assert torch.allclose(m1, q.sum(0), rtol=1e-12) and torch.allclose(m2, q.T @ q, rtol=1e-12)
            assert torch.allclose(cen, q.mean(0), rtol=1e-12)


def test_compiled_noise_estimate_equals_the_tensor_one(monkeypatch):
    """cells.estimate_noise compiled (rings._estimate_noise_kernel) against its tensor path: the same
    bins (depths and scales, exactly) for few blocks (one bin), a depth ramp whose noise grows
    faster than the model (four bins), a uniform scale (four bins collapse to one) and no filled
    block (the unit model)."""
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.cells import cell_prefix, estimate_noise
    from env3d_torch.segmentation.grg import GRGParams

    if not rk.available():
        pytest.skip("numba not importable")
    prm = GRGParams()
    g = torch.Generator().manual_seed(12)
    seen = set()
    for H, W, extra in ((40, 50, 0.0), (240, 320, 3.0), (240, 320, 0.0), (40, 50, None)):
        v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
        z = 0.8 + 2.5 * v / H  # a floor-like ramp of depths
        sz = (prm.sigma_0 + prm.sigma_a * z * z) * (1.0 + (extra or 0.0) * (v / H) ** 2)
        z = z + sz * torch.randn(H, W, generator=g, dtype=torch.float64)
        P = torch.stack([(u - W / 2) / 300 * z, (v - H / 2) / 300 * z, z])[None]
        V = torch.ones(1, 1, H, W, dtype=torch.bool) if extra is not None else torch.zeros(1, 1, H, W, dtype=torch.bool)
        st = cell_prefix(P, V, 5, compile=False)[0]
        a = estimate_noise(st, 0, prm.sigma_a, prm.sigma_0)
        monkeypatch.setattr(rk, "available", lambda: False)
        b = estimate_noise(st, 0, prm.sigma_a, prm.sigma_0)
        monkeypatch.undo()
        assert torch.equal(a.zk, b.zk) and torch.equal(a.nuk, b.nuk)
        seen.add(a.zk.numel())
    assert seen == {1, 4}


@pytest.mark.parametrize("size", [(120, 160, 5), (300, 400, 4)])
def test_compiled_seed_blocks_equal_the_tensor_tests(size):
    """grg._seed_blocks (the block tests before the seed labelling: noise bounds, planar and interior
    blocks, the normal-noise scale, the homogeneous-normal test) compiled
    (rings._seed_blocks_kernel) against its tensor form, on block statistics of two planes, a rough
    part, holes and noise, with one and with four noise bins, below and above 4096 blocks (the noise
    model's two forms): the same planar and interior blocks, the same scale and bounds (exactly);
    seeds on the planes only."""
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.cells import cell_prefix, NoiseModel
    from env3d_torch.segmentation.grg import GRGParams, _seed_blocks

    if not rk.available():
        pytest.skip("numba not importable")
    H, W, c = size
    g = torch.Generator().manual_seed(6)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    x, y = (u - W / 2) / 300, (v - H / 2) / 300
    z = torch.where(u < W / 3, 1.2 / (1 - 0.5 * x), torch.full_like(x, 1.5))  # two planes, the right third rough (1 cm)
    z = z * (1 + 1.5e-3 * torch.randn(H, W, generator=g, dtype=torch.float64)) + 0.01 * torch.randn(H, W, generator=g, dtype=torch.float64) * (u > 2 * W / 3)
    P = torch.stack([x * z, y * z, z])[None]
    V = torch.rand(1, 1, H, W, generator=g) > 0.1
    V[..., : H // 5, : W // 6] = False
    st, bmu, blam, bvec = cell_prefix(P, V, c, compile=False)
    prm = GRGParams()
    bins = (torch.tensor([1.3], dtype=torch.float64), torch.tensor([1.4], dtype=torch.float64))
    for zk, nuk in (bins, (torch.tensor([1.2, 1.4, 1.6, 1.8], dtype=torch.float64), torch.tensor([1.0, 1.3, 0.9, 1.6], dtype=torch.float64))):
        nm_t = NoiseModel(zk, nuk, prm.sigma_a, prm.sigma_0)
        sig_t, pl_t, in_t = _seed_blocks(st, bmu, blam, bvec, nm_t, prm)
        from env3d_torch.segmentation.grg import _NU_N_REF

        sig_c, pl_c, in_c, nu_c = rk._seed_blocks_kernel(*(t[0].contiguous().numpy() for t in (st.mu, st.normal, st.ok, st.rms, st.n, st.lam, bmu, blam, bvec)),
                                                         st.mu[0].norm(dim=-1).numpy(), bmu[0].norm(dim=-1).numpy(),
                                                         *nm_t.kernel_args(), float(prm.k_rms), float(_NU_N_REF), math.radians(3.0), math.radians(20.0))
        assert np.array_equal(pl_c, pl_t.numpy()) and np.array_equal(in_c, in_t.numpy())
        assert float(nu_c) == float(nm_t.normal_scale)
        fin = np.isfinite(sig_t.numpy())
        assert np.array_equal(np.isfinite(sig_c), fin) and np.array_equal(sig_c[fin], sig_t.numpy()[fin])
        Hc, Wc = in_c.shape
        cols = (np.arange(Wc) + 0.5) * c
        assert in_c[:, cols < W / 3 - c].sum() > 10 and in_c[:, cols > 2 * W / 3 + c].sum() == 0
        assert pl_c.sum() > in_c.sum() > 0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_block_prefix_equals_the_tensor_statistics(dtype):
    """rings.cell_prefix_numba (block moments, block planes, 3x3 neighbourhood moments and their
    eigen solutions) against cells.cell_stats / box_moments / sym3_eig on a curved noisy surface with
    holes and a frame size that is no multiple of the block: the same valid blocks, values to float64
    rounding for either input dtype (both forms sum in float64), the same NaN pattern of empty blocks."""
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.cells import cell_stats, box_moments, sym3_eig

    if not rk.available():
        pytest.skip("numba not importable")
    g = torch.Generator().manual_seed(2)
    H, W, c = 93, 130, 5
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    z = 1.4 + 0.2 * torch.sin(u / 17) + 0.1 * (v / H) ** 2 + 1e-3 * torch.randn(H, W, generator=g, dtype=torch.float64)
    P = torch.stack([(u - W / 2) / 300 * z, (v - H / 2) / 300 * z, z])[None].to(dtype)
    V = torch.rand(1, 1, H, W, generator=g) > 0.15
    V[..., :20, :30] = False  # empty blocks
    st, bmu, blam, bvec = rk.cell_prefix_numba(P, V, c, 0.75)
    ref = cell_stats(P, V, c, 0.75)
    _, rmu, rcov = box_moments(ref)
    rlam, rvec = sym3_eig(rcov)
    tol = 1e-12
    assert torch.equal(st.n, ref.n) and torch.equal(st.ok, ref.ok) and int((~st.ok).sum()) > 20
    ok = st.ok
    for a, b, t in ((st.mu, ref.mu, tol), (st.cov, ref.cov, tol * 1e-4), (st.lam, ref.lam, tol * 1e-4), (st.rms, ref.rms, tol * 0.1)):
        assert torch.allclose(a[ok], b[ok], atol=t, rtol=0), (float((a[ok] - b[ok]).abs().max()), t)
    assert float((st.normal[ok] * ref.normal[ok]).sum(-1).min()) > 1 - 1e-6
    fin = torch.isfinite(rlam).all(-1)
    assert torch.equal(torch.isfinite(blam).all(-1), fin)
    assert torch.allclose(bmu, rmu, atol=tol), float((bmu - rmu).abs().max())
    btol = 1e-14
    assert torch.allclose(blam[fin], rlam[fin], atol=btol, rtol=0), float((blam[fin] - rlam[fin]).abs().max())
    assert float((bvec[fin] * rvec[fin]).sum(-1).abs().min()) > 1 - 1e-5
    # the raw block moments the compiled pass hands to grg._cell_moments: its tensor formula's
    # values bit for bit (zero where a block does not count)
    from dataclasses import replace
    from env3d_torch.segmentation.grg import _cell_moments

    assert st.raw is not None
    for a, b in zip(_cell_moments(st, 0), _cell_moments(replace(st, raw=None), 0)):
        assert a.shape == b.shape and a.dtype == b.dtype and torch.equal(a, b)
        assert torch.equal(torch.signbit(a), torch.signbit(b))


def test_compiled_cell_border_pairs_equal_the_tensor_ones(monkeypatch):
    """graph._cell_border_pairs compiled (rings._cell_border_pairs_kernel) against its tensor code:
    the same pairs in the same order on random block label grids with free blocks, one row or
    column, and a single block."""
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.graph import _cell_border_pairs

    if not rk.available():
        pytest.skip("numba not importable")
    g = torch.Generator().manual_seed(5)
    grids = [torch.randint(-1, k, (h, w), generator=g) for h, w, k in ((17, 23, 4), (1, 9, 3), (9, 1, 3), (1, 1, 2), (40, 31, 12))]
    grids.append(torch.full((6, 7), 2, dtype=torch.long))
    got = [_cell_border_pairs(Lc) for Lc in grids]
    monkeypatch.setattr(rk, "available", lambda: False)
    for Lc, (a, b) in zip(grids, got):
        ra, rb = _cell_border_pairs(Lc)
        assert a.dtype == ra.dtype == torch.int64 and torch.equal(a, ra) and torch.equal(b, rb)
    assert sum(int(a.numel()) for a, _ in got) > 100


def test_compiled_cell_growing_and_region_sums_equal_the_torch_ones(monkeypatch):
    """grg._grow_cells / grg._region_fit with the compiled rings and region sums (rings.py) against
    their tensor code: the same block labels after growing seeds over a two-plane crease with noise,
    the same region moments bit for bit."""
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation import grg
    from env3d_torch.segmentation.cells import cell_stats, cos_incidence

    if not rk.available():
        pytest.skip("numba not importable")
    P, V, gt, _, _, g = _crease_points(6)
    st = cell_stats(P[None], V[None, None], 5)
    ms = grg._cell_moments(st, 0)
    Hc, Wc = st.n.shape[1:]
    Lc = torch.full((Hc, Wc), -1, dtype=torch.long)
    Lc[2:4, 2:4] = 0  # two seeds, one per face
    Lc[2:4, Wc - 4:Wc - 2] = 1
    sig_c = torch.full((Hc, Wc), 2e-3, dtype=torch.float64) * cos_incidence(st.normal[0], st.mu[0])
    planar = st.ok[0] & (st.rms[0] <= 2.0 * sig_c)
    prm = grg.GRGParams()
    a = grg._grow_cells(Lc, planar, st.n[0], st.mu[0], st.normal[0], sig_c, ms, prm)
    ra = grg._region_fit(a, *ms, 2)
    monkeypatch.setattr(rk, "available", lambda: False)
    b = grg._grow_cells(Lc, planar, st.n[0], st.mu[0], st.normal[0], sig_c, ms, prm)
    rb = grg._region_fit(b, *ms, 2)
    assert torch.equal(a, b)
    grown = a >= 0
    assert int(grown.sum()) > 150  # 8 rings around each 2x2 seed
    gt_c = gt[2::5, 2::5][:Hc, :Wc]  # the GT face at the block centres
    assert float((a[grown] == gt_c[grown]).double().mean()) > 0.95  # each face grew from its own seed
    for x, y in zip(ra, rb):
        assert torch.equal(x, y)


def test_compiled_smooth_pairs_equal_the_torch_ones():
    """graph.merge_segments' smooth-border count: the compiled pass (rings._smooth_pairs_kernel)
    equals graph._smooth_pairs on the border pairs of a noisy crease and of a coplanar split, with
    the inner probing on and off."""
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.graph import _smooth_pairs, _gap_pairs

    if not rk.available():
        pytest.skip("numba not importable")
    P, V, L, pl1, pl2, g = _crease_points(8)
    H, W = V.shape
    L = L.clone()
    L[: H // 2][L[: H // 2] == 0] = 2  # face 0 split in two segments (a coplanar border)
    L[torch.rand(H, W, generator=g) < 0.05] = -1
    pa, pb = _gap_pairs(L, 1)
    Lf, Pf = L.reshape(-1), P.reshape(3, -1).clone()
    art = pa[(torch.rand(pa.numel(), generator=g) < 0.3)]
    Pf[2, art] += 0.05  # border artefacts: only the pixels further inside fit
    lo, hi = torch.minimum(Lf[pa], Lf[pb]), torch.maximum(Lf[pa], Lf[pb])
    uk, inv = torch.unique(lo * 3 + hi, return_inverse=True)
    E = int(uk.numel())
    n0 = torch.tensor(pl1[0], dtype=torch.float64)
    nt = torch.stack([n0 / n0.norm()] * E).float()  # every edge tested against face 0's plane
    dt_ = torch.full((E,), float(pl1[1]) / float(n0.norm()), dtype=torch.float32)
    rms = torch.full((E,), 1e-3, dtype=torch.float64)
    sig = (torch.full((H, W), 2e-3) * (1 + torch.rand(H, W, generator=g))).float()
    for inner in (0, 3):
        a = _smooth_pairs(pa, pb, inv, Pf, Lf, sig, nt, dt_, rms, 3.0, inner, E, H * W)
        b = rk._smooth_pairs_kernel(pa.numpy(), pb.numpy(), inv.numpy(), Pf.numpy(), Lf.numpy(), sig.reshape(-1).numpy(),
                                    nt.numpy(), dt_.numpy(), rms.float().numpy(), np.float32(3.0), inner, E)
        assert torch.equal(a, torch.from_numpy(b)) and float(a.sum()) > 10
    assert float(a.sum()) > float(_smooth_pairs(pa, pb, inv, Pf, Lf, sig, nt, dt_, rms, 3.0, 0, E, H * W).sum())


@pytest.mark.parametrize("eiv", [False, True])
def test_compiled_plane_fits_equal_the_eigh_ones(eiv, monkeypatch):
    """grg.plane_from_moments compiled (closed-form eigen solution, fits_jit._planes_fit_kernel)
    against its tensor code (LAPACK's eigh) on flat, elongated, far and degenerate (empty, a single point) moment sums:
    the same normals (both facing the camera), d, centroids and eigenvalues to float rounding."""
    from env3d_torch.segmentation import fits_jit, grg

    if not fits_jit.available():
        pytest.skip("numba not importable")
    rng = np.random.default_rng(5)
    scales = [(1.0, 0.5, 0.002), (2.0, 0.02, 0.001), (0.3, 0.3, 0.3), (0.05, 0.01, 0.0005)]
    n, s1, s2 = [], [], []
    for k in range(40):
        q = rng.normal(size=(200, 3)) * np.array(scales[k % 4])
        A, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        q = q @ A.T + np.array([0.3, -0.2, 1.0 + 0.1 * k])
        n.append(200.0), s1.append(q.sum(0)), s2.append(q.T @ q)
    n += [0.0, 1.0]
    s1 += [np.zeros(3), np.array([0.1, 0.2, 1.5])]
    s2 += [np.zeros((3, 3)), np.outer([0.1, 0.2, 1.5], [0.1, 0.2, 1.5])]
    n, s1, s2 = (torch.from_numpy(np.asarray(x, np.float64)) for x in (n, np.stack(s1), np.stack(s2)))
    a = [x.numpy() for x in grg.plane_from_moments(n, s1, s2, eiv)]
    monkeypatch.setattr(fits_jit, "available", lambda: False)
    b = [x.numpy() for x in grg.plane_from_moments(n, s1, s2, eiv)]
    # the closed form loses a few more digits than LAPACK on elongated segments far away (raw
    # moments of ~5 m points, lambda_min ~1e-6 m^2): 1e-9 in the normal, physically nothing
    for x, y, t in zip(a, b, (1e-8, 1e-8, 1e-12, 1e-11)):
        assert np.allclose(x[:40], y[:40], atol=t, rtol=0), float(np.abs(x[:40] - y[:40]).max())
    assert np.all(np.isfinite(a[0])) and np.allclose(np.linalg.norm(a[0], axis=1), 1.0)
    assert np.allclose(a[0][40], b[0][40]) and np.allclose(a[3][40:], b[3][40:])  # degenerate: as LAPACK


def test_compiled_free_mask_equals_the_torch_one():
    from env3d_torch.segmentation import rings as rk

    if not rk.available():
        pytest.skip("numba not importable")
    g = torch.Generator().manual_seed(2)
    H, W = 40, 50
    z = 1.0 + 0.01 * torch.randn(H, W, generator=g)
    z[10:20, 10:30] += 0.3  # a step: depth jumps along its border
    jump = torch.full((H, W), 0.05)
    L = torch.where(torch.rand(H, W, generator=g) < 0.3, torch.zeros(H, W, dtype=torch.long), torch.full((H, W), -1))
    V = torch.rand(H, W, generator=g) > 0.05
    jh = (z[:, 1:] - z[:, :-1]).abs() > jump[:, 1:]
    jv = (z[1:, :] - z[:-1, :]).abs() > jump[1:, :]
    cut = torch.zeros(H, W, dtype=torch.bool)
    cut[:, 1:] |= jh
    cut[:, :-1] |= jh
    cut[1:, :] |= jv
    cut[:-1, :] |= jv
    ref = (V & (L < 0) & ~cut).numpy()
    pix = np.flatnonzero(V.numpy())
    comp = rk._free_components_kernel(pix, z.reshape(-1).numpy(), jump.reshape(-1).numpy(), L.reshape(-1).numpy(), H, W,
                                      torch.zeros(3, H * W).numpy(), torch.zeros(H * W).numpy(), 1)[1]
    got = comp.reshape(H, W) > 0  # every free pixel next to no jump is in a component
    assert cut.sum() > 20 and np.array_equal(ref, got)



def test_compiled_free_components_and_component_planes_equal_the_tensor_path(monkeypatch):
    """classify._free_components (its compiled gather of the components' pixels, points and noise
    bounds) and _add_component_planes (its compiled inlier test) against the tensor code, through
    leftover_planes on a frame with unlabelled planar patches, a curved patch and depth jumps: the
    same component tables, noise image, labels and added planes."""
    from env3d_torch.segmentation import classify as cl, grg, rings as rk
    from env3d_torch.segmentation.cells import NoiseModel

    if not rk.available():
        pytest.skip("numba not importable")
    g = torch.Generator().manual_seed(3)
    H, W, f = 60, 80, 100.0
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    z = 1.5 + 0.002 * u  # a slanted plane
    z[5:25, 5:35] = 1.2  # a box face in front (depth jumps around it)
    z[35:55, 45:75] = 1.0 + 0.002 * ((u[35:55, 45:75] - 60) ** 2)  # a curved patch
    z = z + 0.001 * torch.randn(H, W, generator=g)
    P = torch.stack([(u - W / 2) * z / f, (v - H / 2) * z / f, z])
    V = torch.rand(H, W, generator=g) > 0.02
    L = torch.full((H, W), -1, dtype=torch.long)
    L[:, :3] = 0  # one labelled strip
    sigp = (2e-4 + 1.425e-3 * z * z).expand(H, W)[:, :W]
    jump = 8.0 * z / f + 6.0 * sigp
    prm = grg.GRGParams(s_min_plane=30)
    noise = NoiseModel(torch.tensor([1.0], dtype=torch.float64), torch.tensor([1.0], dtype=torch.float64), 1.425e-3, 2e-4)

    def run():
        m = grg._Models(torch.device("cpu"))
        fc = cl._free_components(L, P, V, sigp, jump, prm)
        lab = cl.leftover_planes(L, P, V, m, noise, sigp, jump, prm)
        return fc, lab, m

    fa, la, ma = run()
    with monkeypatch.context() as mp:
        mp.setattr(rk, "available", lambda: False)
        fb, lb, mb = run()
    assert fa is not None and int(fa[4].sum()) >= 2  # at least two big components
    for x, y in zip(fa[3:], fb[3:]):  # areas, big, sel, cid, pts, sigf, moments
        assert x.dtype == y.dtype and torch.equal(x, y)
    assert torch.equal(la, lb) and int((la > 0).sum()) > 400  # the box face became a plane
    assert len(ma) == len(mb) >= 1 and torch.equal(ma.n, mb.n) and torch.equal(ma.d, mb.d)

def test_bin_moments_compiled_numpy_and_torch_paths_agree():
    from env3d_torch.segmentation.classify import _bin_moments

    g = torch.Generator().manual_seed(1)
    lab = torch.randint(0, 7, (5000,), generator=g).sort().values  # runs, as pixels in image order
    lab[::13] = 3  # and scattered
    pts = torch.randn(3, 5000, generator=g, dtype=torch.float64) + torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64)[:, None]
    a = _bin_moments(lab, pts, 8)  # CPU without autograd: compiled (or NumPy)
    b = _bin_moments(lab, pts.clone().requires_grad_(True), 8)  # torch bincount
    for x, y in zip(a, b):
        assert x.shape == y.shape and torch.allclose(x, y.detach(), rtol=1e-12, atol=1e-9)
    assert float(a[0][7]) == 0.0 and float(a[0].sum()) == 5000.0
    assert torch.allclose(a[2][:, 0, 1], a[2][:, 1, 0])


def _random_labels_points(seed: int, H: int, W: int, R: int):
    """Random labels in ``[-1, R)`` ``(H,W)``, float32 points ``(3,H,W)`` scattered around 1.5 m, and
    the seeded generator that drew them (the moment kernels' tests)."""
    g = torch.Generator().manual_seed(seed)
    L = torch.randint(-1, R, (H, W), generator=g)
    P = (torch.randn(3, H, W, generator=g) * 0.1 + torch.tensor([0.0, 0.0, 1.5])[:, None, None]).float()
    return L, P, g


def test_compiled_sub_moments_and_carve_sides_equal_the_array_forms():
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.classify import _bin_moments

    if not rk.available():
        pytest.skip("numba not importable")
    H, W, R = 30, 41, 5
    L, P, g = _random_labels_points(4, H, W, R)
    Ls, Ps = L[::2, ::2].reshape(-1), P[:, ::2, ::2].reshape(3, -1)
    sel = Ls >= 0
    ref = _bin_moments(Ls[sel], Ps[:, sel].double().requires_grad_(True), R)
    got = rk.sub_moments_numba(L, P, 2, R)
    for x, y in zip(got, ref):
        assert torch.allclose(x, y.detach(), rtol=1e-12, atol=1e-12)
    n = torch.nn.functional.normalize(torch.randn(R, 3, generator=g, dtype=torch.float64), dim=1)
    d = -(n @ torch.tensor([0.0, 0.0, 1.5], dtype=torch.float64))
    sg = torch.full((H // 2 + 1, W // 2 + 1), 0.02)[: L[::2, ::2].shape[0], : L[::2, ::2].shape[1]]
    take = torch.tensor([True, True, False, True, True])
    S2 = rk.carve_sides_numba(L[::2, ::2], P[:, ::2, ::2], sg, take, n, d, 2.0)
    lab = L[::2, ::2]
    p = P[:, ::2, ::2]
    nt, dt = n.float()[lab.clamp_min(0)], d.float()[lab.clamp_min(0)]
    dot = nt[..., 0] * p[0] + nt[..., 1] * p[1] + nt[..., 2] * p[2]
    r = dot + dt
    ci = (dot.abs() / (p * p).sum(0).clamp_min(1e-24).sqrt()).clamp_min(0.2)
    out = (lab >= 0) & take[lab.clamp_min(0)] & (r.abs() > 2.0 * sg * ci)
    assert out.sum() > 20
    assert np.array_equal(S2[0].astype(bool), (out & (r > 0)).numpy()) and np.array_equal(S2[1].astype(bool), (out & (r < 0)).numpy())


def test_compiled_sub_moment_moves_equal_the_tensor_ones(monkeypatch):
    """grg._SubMoments.move compiled (rings._sub_move_kernel) gives the tensor code's moment sums
    bit for bit: random label changes (to and from unlabelled) of pixels on and off the subsample
    grid, applied twice."""
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.grg import _SubMoments

    if not rk.available():
        pytest.skip("numba not importable")
    H, W, R = 31, 40, 6
    L, P, _ = _random_labels_points(5, H, W, R)
    ms = []
    for avail in (True, False):
        monkeypatch.setattr(rk, "available", lambda avail=avail: avail)
        m = _SubMoments(L, P, R)
        g2 = torch.Generator().manual_seed(6)
        for _ in range(2):
            idx = torch.randperm(H * W, generator=g2)[:300]
            old = L.reshape(-1)[idx]
            new = torch.randint(-1, R, (300,), generator=g2)
            m.move(idx, old, new)
        ms.append((m.m0.clone(), m.m1.clone(), m.m2.clone()))
    monkeypatch.undo()
    for x, y in zip(*ms):
        assert x.dtype == torch.float64 and torch.equal(x, y)
    assert not torch.equal(ms[0][0], _SubMoments(L, P, R).m0)  # the moves changed the sums


def test_compiled_pixel_borders_equal_the_torch_ones(monkeypatch):
    """grg._pixel_borders through rings.pixel_borders_numba and through the torch ops (numba
    switched off): the same pixel labels on block labels with planes, a cylinder and "other"."""
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.grg import _pixel_borders, GRGParams, CYL, OTHER

    if not rk.available():
        pytest.skip("numba not importable")
    z, K, lab, pl1, pl2 = _crease(noise=2e-3)
    fr = _frames(z, K)
    P = (env3d_torch.unproject(fr) * fr.valid)[0]
    V = fr.valid[0, 0].clone()
    V[torch.rand(V.shape, generator=torch.Generator().manual_seed(1)) < 0.05] = False
    c = 8
    Hc, Wc = P.shape[1] // c, P.shape[2] // c
    Lc = torch.from_numpy(lab.astype(np.int64))[c // 2::c, c // 2::c][:Hc, :Wc].clone()
    Lc[2:4, 2:5] = 2
    Lc[-3:, :3] = 3
    Lc[5, 5] = -1
    m = _models_of([pl1, pl2, ((0, 0, -1.0), 1.0), ((0, 0, -1.0), 1.0)])
    f64 = lambda v: torch.as_tensor(v, dtype=torch.float64)  # noqa: E731
    m.type[2], m.type[3] = CYL, OTHER
    m.n[2], m.o[2], m.r[2] = f64([0, 1.0, 0]), f64([-0.3, 0, 1.6]), f64(0.2)
    Pp, Vp = P[:, : Hc * c, : Wc * c], V[: Hc * c, : Wc * c]
    sig = (torch.full(Vp.shape, 2e-3) * (1 + torch.rand(Vp.shape, generator=torch.Generator().manual_seed(2)))).float()
    a = _pixel_borders(Lc, m, Pp, Vp, sig, c, GRGParams())
    monkeypatch.setattr(rk, "available", lambda: False)
    b = _pixel_borders(Lc, m, Pp, Vp, sig, c, GRGParams())
    assert a.shape == b.shape and torch.equal(a, b)
    assert int((a != Lc.repeat_interleave(c, 0).repeat_interleave(c, 1)).sum()) > 200  # the borders did decide


@pytest.mark.parametrize("scene", ["box", "can"])
def test_segment_without_numba_gives_the_same_result(scene, monkeypatch):
    """The compiled CPU kernels (segmentation/rings.py, fits_jit.py) against the array code they
    replace: segment() with numba switched off gives the same labels, classes and parameters."""
    from env3d_torch.segmentation import rings as rk, fits_jit

    if not rk.available():
        pytest.skip("numba not importable")
    z, K = (box_scene()[:2] if scene == "box" else can_scene()[:2])
    col = np.random.default_rng(0).random((3,) + z.shape).astype(np.float32)
    fr = Frames.from_depth(torch.from_numpy(z)[None], torch.from_numpy(K)[None], color=torch.from_numpy(col)[None])
    a = segment(fr)[0]
    monkeypatch.setattr(rk, "available", lambda: False)
    monkeypatch.setattr(fits_jit, "available", lambda: False)
    b = segment(fr)[0]
    assert torch.equal(a.labels, b.labels) and len(a.segments) == len(b.segments) > 0
    for sa, sb in zip(a.segments, b.segments):
        assert sa.cls == sb.cls and sa.n_pixels == sb.n_pixels
        for k in sa.params:
            assert torch.allclose(torch.as_tensor(sa.params[k]), torch.as_tensor(sb.params[k]), atol=1e-5), k
        assert torch.allclose(sa.color, sb.color, atol=1e-6)
        assert (sa.hull is None) == (sb.hull is None)
        if sa.hull is not None:
            assert sa.hull.shape == sb.hull.shape and torch.allclose(sa.hull, sb.hull, atol=1e-5)
            assert len(sa.holes) == len(sb.holes)


def test_segment_without_numba_equals_the_kernels_on_a_real_cloud(monkeypatch):
    """The PCL ``office1`` cloud, where the tensor path's float32 block sums used to flip block
    decisions of the re-split (164k px in other segments): with the float64 sums of cells.cell_stats
    the array code (what a GPU runs) gives the kernels' labels and classes (skips without the data)."""
    from env3d_torch.segmentation import rings as rk, fits_jit

    if not rk.available():
        pytest.skip("numba not importable")
    pcd = env3d_torch.data_root() / "pcl_organized" / "office1.pcd"
    if not pcd.exists():
        pytest.skip(f"data missing: {pcd}")
    fr = Frames.from_files([pcd], torch.tensor([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]]))
    a = segment(fr)[0]
    monkeypatch.setattr(rk, "available", lambda: False)
    monkeypatch.setattr(fits_jit, "available", lambda: False)
    b = segment(fr)[0]
    assert len(a.segments) > 20
    assert torch.equal(a.labels, b.labels)
    assert [(s.id, s.cls) for s in a.segments] == [(s.id, s.cls) for s in b.segments]


def _strip_scene(seed=0, z0=2.0, width=0.02, height=0.4, f=500.0, H=160, W=120):
    """A vertical strip facing the camera (normal tilted 20 deg about y) ``width`` m wide at ``z0``
    m, Kinect depth noise (``1.425e-3 z^2``, along the rays). Returns depth, K, label, normal, d."""
    a = math.radians(20.0)
    n = np.array([math.sin(a), 0.0, -math.cos(a)])
    u = np.array([math.cos(a), 0.0, math.sin(a)])
    c = np.array([0.0, 0.0, z0])
    inside = lambda x: (np.abs((x - c) @ u) <= width / 2) & (np.abs(x[..., 1]) <= height / 2)  # noqa: E731
    z, K, lab = _cast(H, W, f, [(n, -n @ c, inside, 0)])
    rng = np.random.default_rng(seed)
    z = np.where(z > 0, z + rng.normal(0.0, 1.0, z.shape) * 1.425e-3 * z.astype(np.float64) ** 2, 0.0).astype(np.float32)
    return z, K, lab, n, -n @ c


def test_errors_in_variables_plane_from_moments_and_ransac_planes_on_a_narrow_strip():
    """A 2 cm strip at 2 m with Kinect noise (sigma 5.7 mm, the strip ~1 noise width wide): the
    PCA normal of its moments tilts towards the strip's narrow direction; the errors-in-variables
    normal (rank-one ray noise, n ~ C^-1 mu) recovers it (NumPy and torch paths alike), and the
    RANSAC planes of the strip use it (not with ``eiv_var = 0``). On a wide clean plane both agree."""
    from env3d_torch.segmentation.classify import ransac_planes
    from env3d_torch.segmentation.grg import GRGParams, plane_from_moments

    e_pca, e_eiv, e_r0 = [], [], []
    for seed in range(4):
        z, K, lab, n_gt, d_gt = _strip_scene(seed=seed)
        fr = _frames(z, K)
        H, W = z.shape
        P = (env3d_torch.unproject(fr) * fr.valid)[0].reshape(3, -1)
        idx = torch.nonzero(fr.valid[0, 0].reshape(-1) & torch.from_numpy(lab.reshape(-1) == 0)).squeeze(1)
        q = P[:, idx].T.to(torch.float64)
        m = (torch.tensor([float(q.shape[0])], dtype=torch.float64), q.sum(0)[None], (q.T @ q)[None])
        n0 = plane_from_moments(*m)[0][0]
        n1, d1, _, lam1 = plane_from_moments(*m, eiv=True)
        n2 = plane_from_moments(*(t.clone().requires_grad_(True) for t in m), eiv=True)[0][0]  # the torch path
        assert torch.allclose(n1[0], n2.detach(), atol=1e-9)
        assert float(lam1[0, 0]) == pytest.approx(float(n1[0] @ (m[2][0] / m[0][0] - torch.outer(m[1][0], m[1][0]) / m[0][0] ** 2) @ n1[0]), rel=1e-6)
        e_pca.append(_angle(n0.numpy(), n_gt))
        e_eiv.append(_angle(n1[0].numpy(), n_gt))
        sigf = (1.425e-3 * P[2].to(torch.float64) ** 2)
        out = ransac_planes(idx, P, sigf, H, W, GRGParams(), torch.Generator().manual_seed(seed))
        assert len(out) >= 1 and out[0][0].numel() > 0.8 * idx.numel()
        assert _angle(out[0][1][0].numpy(), n_gt) < 6.0
        # eiv_var = 0: PCA refits (the strip's narrow variance is ~1 noise variance, far below 50)
        out0 = ransac_planes(idx, P, sigf, H, W, GRGParams(eiv_var=0.0), torch.Generator().manual_seed(seed))
        e_r0.append(_angle(out0[0][1][0].numpy(), n_gt) if out0 else 90.0)
    assert np.mean(e_pca) > 20.0 and np.mean(e_eiv) < 4.0  # degrees
    assert np.mean(e_r0) > 20.0
    # a wide clean plane: the same normal
    z, K, lab, n_gt, _ = _strip_scene(width=0.6)
    q = (env3d_torch.unproject(_frames(z, K)))[0].reshape(3, -1)[:, torch.from_numpy(lab.reshape(-1) == 0)].T.to(torch.float64)
    m = (torch.tensor([float(q.shape[0])], dtype=torch.float64), q.sum(0)[None], (q.T @ q)[None])
    assert _angle(plane_from_moments(*m)[0][0].numpy(), plane_from_moments(*m, eiv=True)[0][0].numpy()) < 0.5


def test_carving_finds_a_narrow_frontal_edge_held_by_a_grazing_panel():
    """The 2 cm front edge of a side panel seen at a grazing angle, at 2 m with Kinect noise (sigma
    5.7 mm: the edge is ~1 noise width wide), all its pixels held by the panel's segment: the carving
    fits the edge by an errors-in-variables plane, which is frontal (the PCA plane of so narrow a
    strip turns towards the panel's normal, and the merge's normal test then rejected the set: no
    carving, measured), so the edge becomes a plane segment of its own."""
    from env3d_torch.segmentation.grg import _carve, _Models, GRGParams, PLANE, plane_from_moments

    xs, z0, th, f = -0.3, 2.0, 0.02, 500.0
    planes = [((1.0, 0, 0), -xs, lambda x: (x[..., 2] >= z0) & (x[..., 2] <= 2.6) & (np.abs(x[..., 1]) < 0.2), 0),  # panel x = xs
              ((0, 0, -1.0), z0, lambda x: (x[..., 0] >= xs - th) & (x[..., 0] <= xs) & (np.abs(x[..., 1]) < 0.2), 1),  # its edge
              ((0, 0, -1.0), 3.0, None, 2)]  # the wall behind
    for seed in range(3):
        z, K, lab = _cast(160, 200, f, planes)
        rng = np.random.default_rng(seed)
        z = np.where(z > 0, z + rng.normal(0, 1, z.shape) * 1.425e-3 * z.astype(np.float64) ** 2, 0).astype(np.float32)
        fr = _frames(z, K)
        P = (env3d_torch.unproject(fr) * fr.valid)[0]
        V = fr.valid[0, 0]
        truth = torch.from_numpy(lab.astype(np.int64))
        L = torch.where(V, torch.where(truth == 2, 1, torch.zeros_like(truth)), torch.full_like(truth, -1))  # edge held by the panel
        models = _Models(torch.device("cpu"))
        for k in (0, 1):
            q = P[:, L == k].T.to(torch.float64)
            m = (torch.tensor(float(q.shape[0]), dtype=torch.float64), q.sum(0), q.T @ q)
            n, d, mu, lam = plane_from_moments(m[0][None], m[1][None], m[2][None])
            models.add(PLANE, n[0], d[0], mu[0], torch.zeros((), dtype=torch.float64), *m, s=lam[0, 0].sqrt())
        cv = _carve(L, P, models, 1.425e-3 * P[2] ** 2, lambda zz: 1.425e-3 * zz * zz, GRGParams(), f, 8, torch.ones(2, dtype=torch.bool))
        assert cv is not None and len(models) == 3
        pix, old, new = cv
        edge_sub = int(((truth == 1) & V)[::2, ::2].sum())
        assert bool((new == 2).all()) and bool((old == 0).all())
        assert float((truth.reshape(-1)[pix] == 1).double().mean()) > 0.95 and pix.numel() > 0.6 * edge_sub
        assert _angle(models.n[2].numpy(), [0, 0, -1.0]) < 25.0  # frontal (the panel's normal is 90 deg away)


def _planes_as_models(L, P, ids):
    """A model table with the plain plane fits of the label sets ``ids`` of ``L`` (float64 moments)."""
    from env3d_torch.segmentation.grg import _Models, PLANE, plane_from_moments

    models = _Models(torch.device("cpu"))
    for k in ids:
        q = P[:, L == k].T.to(torch.float64)
        m = (torch.tensor(float(q.shape[0]), dtype=torch.float64), q.sum(0), q.T @ q)
        n, d, mu, lam = plane_from_moments(m[0][None], m[1][None], m[2][None])
        models.add(PLANE, n[0], d[0], mu[0], torch.zeros((), dtype=torch.float64), *m, s=lam[0, 0].sqrt())
    return models


def _kinect(z, seed):
    rng = np.random.default_rng(seed)
    return np.where(z > 0, z + rng.normal(0, 1, z.shape) * 1.425e-3 * z.astype(np.float64) ** 2, 0).astype(np.float32)


def test_final_merge_keeps_parallel_faces_a_step_apart_at_kinect_noise():
    """A door 2 cm in front of the carcass beside it, at 2 m with Kinect noise (sigma 5.7 mm: the
    step is 3.5 pixel noise widths, and the union of the two faces is still one plane within the
    noise): the final merge joined them before (``k_step = 0``, measured); the border step test
    keeps them apart. Two parts of one plane, and the same faces without a step, still merge."""
    from env3d_torch.segmentation.graph import merge_segments
    from env3d_torch.segmentation.grg import GRGParams

    f = 500.0
    noise = lambda zz: 1.425e-3 * zz * zz  # noqa: E731
    for step, seed in ((0.02, 0), (0.02, 1), (0.0, 2)):
        door = ((0, 0, -1.0), 2.0, lambda x: (x[..., 0] <= 0.12) & (np.abs(x[..., 1]) < 0.25), 0)
        carcass = ((0, 0, -1.0), 2.0 + step, lambda x: (x[..., 0] > 0.12) & (np.abs(x[..., 1]) < 0.25), 1)
        z, K, lab = _cast(160, 200, f, [door, carcass, ((0, 0, -1.0), 3.0, None, 2)])
        fr = _frames(_kinect(z, seed), K)
        P = (env3d_torch.unproject(fr) * fr.valid)[0]
        V = fr.valid[0, 0]
        L = torch.where(V, torch.from_numpy(lab.astype(np.int64)), torch.full(V.shape, -1, dtype=torch.long))
        sig = noise(P[2])
        jump = 8.0 * P[2] / f + 6.0 * sig
        merged = {}
        for ks in (0.0, 2.5):
            lut = merge_segments(L, _planes_as_models(L, P, (0, 1, 2)), P, sig, jump, noise, GRGParams(k_step=ks))
            merged[ks] = int(lut[0]) == int(lut[1])
        if step > 0:
            assert merged[0.0] and not merged[2.5], merged  # joined without the test, apart with it
        else:
            assert merged[0.0] and merged[2.5], merged  # one plane: merges either way


def test_strip_plane_is_not_tilted_by_a_grazing_side_face():
    """A table leg (5 x 5 cm) at 2.5 m with Kinect noise, its segment holding the leg's front face
    and its side face seen at a grazing angle (cos ~0.2, ~20 % of the pixels, up to 5 cm behind
    the front plane, most within the pixel tolerance of the tilted plane): the trimmed fit keeps
    the band and tilts by ~23 deg (``strip_keep = 1``, measured); the least-trimmed fit of strips
    (``strip_keep = 0.7``) by 4-8 deg."""
    from env3d_torch.segmentation.describe import describe_frame
    from env3d_torch.segmentation.grg import FrameSeg, GRGParams

    f, x0, z0, w = 500.0, 0.45, 2.5, 0.05
    front = ((0, 0, -1.0), z0, lambda x: (np.abs(x[..., 0] - x0) <= w / 2) & (np.abs(x[..., 1]) < 0.35), 0)
    side = ((-1.0, 0, 0), x0 - w / 2, lambda x: (x[..., 2] >= z0) & (x[..., 2] <= z0 + w) & (np.abs(x[..., 1]) < 0.35), 0)
    noise = lambda zz: 1.425e-3 * zz * zz  # noqa: E731
    errs = {1.0: [], 0.7: []}
    for seed in range(3):
        z, K, lab = _cast(160, 240, f, [front, side, ((0, 0, -1.0), 3.2, None, 1)])
        fr = _frames(_kinect(z, seed), K)
        P = (env3d_torch.unproject(fr) * fr.valid)[0]
        V = fr.valid[0, 0]
        L = torch.where(V & torch.from_numpy(lab == 0), 0, -1)
        e = torch.zeros(1, dtype=torch.float64)
        for keep in errs:
            fs = FrameSeg(L, torch.zeros(1, dtype=torch.long), torch.tensor([[0, 0, -1.0]], dtype=torch.float64), e, e.view(1, 1).expand(1, 3), e, {})
            fs.noise = noise
            fs.prm = GRGParams(strip_keep=keep)
            seg = describe_frame(fs, P, torch.from_numpy(K), hulls=False, k_fit=3.0)[0]
            errs[keep].append(_angle(seg.params["normal"].numpy(), [0, 0, -1.0]))
    assert np.mean(errs[1.0]) > 15.0 and max(errs[0.7]) < 10.0 and np.mean(errs[0.7]) < 0.35 * np.mean(errs[1.0]), errs



def test_compiled_strip_steps_equal_the_array_loop(monkeypatch):
    """describe._strip_planes' concentration steps compiled (fits_jit._strip_steps_kernel, strip by
    strip) against the NumPy / torch loop over all strips: on a grazing leg scene with Kinect noise
    and a wall (a strip and a non-strip), errors-in-variables and PCA, the reported planes agree to
    1e-9 (the same kept pixels), and stay differentiable."""
    from env3d_torch.segmentation import fits_jit
    from env3d_torch.segmentation.describe import _planes_from_cov, _strip_planes

    if not fits_jit.available():
        pytest.skip("numba not importable")
    f, x0, z0, w = 500.0, 0.45, 2.5, 0.05
    front = ((0, 0, -1.0), z0, lambda x: (np.abs(x[..., 0] - x0) <= w / 2) & (np.abs(x[..., 1]) < 0.35), 0)
    side = ((-1.0, 0, 0), x0 - w / 2, lambda x: (x[..., 2] >= z0) & (x[..., 2] <= z0 + w) & (np.abs(x[..., 1]) < 0.35), 0)
    noise = lambda zz: 1.425e-3 * zz * zz  # noqa: E731
    z, K, lab = _cast(160, 240, f, [front, side, ((0, 0, -1.0), 3.2, None, 1)])
    fr = _frames(_kinect(z, 0), K)
    P = (env3d_torch.unproject(fr) * fr.valid)[0].double()
    V = fr.valid[0, 0].numpy()
    parts = [torch.from_numpy(np.flatnonzero(V & (lab == j))) for j in (0, 1)]
    X = torch.cat([P.reshape(3, -1)[:, q] for q in parts], 1).requires_grad_(True)
    hi = np.cumsum([len(q) for q in parts])
    lo = hi - np.array([len(q) for q in parts])
    cen = torch.stack([X[:, a:b].mean(1) for a, b in zip(lo, hi)])
    C = torch.stack([(X[:, a:b] - c[:, None]) @ (X[:, a:b] - c[:, None]).T / (b - a) for a, b, c in zip(lo, hi, cen)])
    for eiv in (True, False):
        S = None
        if eiv:
            q = [X.detach()[:, a:b] * (noise(X.detach()[2, a:b]) / X.detach()[2, a:b])[None] for a, b in zip(lo, hi)]
            S = torch.stack([qq @ qq.T / qq.shape[1] for qq in q])
        n, d, lam = _planes_from_cov(C, cen, S)
        got = _strip_planes(X, lo, hi, S, n, d, lam, cen, noise, 0.7, 10.0)
        with monkeypatch.context() as mp:
            mp.setattr(fits_jit, "available", lambda: False)
            ref = _strip_planes(X, lo, hi, S, n, d, lam, cen, noise, 0.7, 10.0)
        assert torch.allclose(got[0], ref[0], atol=1e-9, rtol=0) and torch.allclose(got[1], ref[1], atol=1e-9, rtol=0)
        assert not torch.equal(got[0][0], n[0])  # the leg is a strip: its plane was refitted
        assert torch.equal(got[0][1], n[1])  # the wall is none
        g, = torch.autograd.grad(got[1][0], X, retain_graph=True)
        assert torch.isfinite(g).all() and g.abs().sum() > 0


def test_compiled_noise_model_equals_the_tensor_one():
    """NoiseModel's compiled path for the segment tables' small float64 inputs (rings._noise_kernel)
    gives the tensor interpolation's values bit for bit: one bin, several bins, a degenerate bin,
    depths outside the bins and at a bin edge."""
    from env3d_torch.segmentation.cells import NoiseModel
    from env3d_torch.segmentation import rings as rk

    if not rk.available():
        pytest.skip("numba not importable")
    g = torch.Generator().manual_seed(0)
    for K in (1, 2, 4):
        zk = torch.sort(torch.rand(K, generator=g, dtype=torch.float64) * 3 + 0.5)[0]
        if K == 4:
            zk[2] = zk[1]
        nm = NoiseModel(zk, torch.rand(K, generator=g, dtype=torch.float64) + 0.5, 1.425e-3, 2e-4)
        for shape in ((7,), (3, 5), (4096,)):
            z = torch.rand(shape, generator=g, dtype=torch.float64) * 5
            z.view(-1)[0] = float(zk[0])
            a = nm(z)
            assert a.shape == z.shape and a.dtype == torch.float64
            assert torch.equal(a, nm.nu(z) * (nm.sigma_0 + nm.sigma_a * z * z))
        z = torch.rand(5000, generator=g, dtype=torch.float64) * 5  # the tensor code's large-input form
        z[:K] = zk
        big = rk._noise_kernel(z.numpy(), nm.zk.numpy(), nm.nuk.numpy(), nm.sigma_a, nm.sigma_0, True)
        assert torch.equal(torch.from_numpy(big), nm(z))
        zs, _ = torch.sort(z)  # ascending depths (the bin search's usual case)
        big = rk._noise_kernel(zs.numpy(), nm.zk.numpy(), nm.nuk.numpy(), nm.sigma_a, nm.sigma_0, True)
        assert torch.equal(torch.from_numpy(big), nm(zs))


def test_compiled_noise_images_equal_the_tensor_ones():
    """NoiseModel on noise images (more than 4096 depths, float32 as the point images or float64)
    runs rings._noise_image_kernel: bit for bit the tensor code's ramps and noise bound in the
    input's dtype (one bin, several bins, a repeated bin, zero depths, depths outside the bins)."""
    from env3d_torch.segmentation.cells import NoiseModel, sigma_model
    from env3d_torch.segmentation import rings as rk

    if not rk.available():
        pytest.skip("numba not importable")
    g = torch.Generator().manual_seed(1)
    for K in (1, 2, 3, 4):
        zk = torch.sort(torch.rand(K, generator=g, dtype=torch.float64) * 4 + 0.3)[0]
        if K == 4:
            zk[2] = zk[1]
        nm = NoiseModel(zk, torch.rand(K, generator=g, dtype=torch.float64) * 2 + 0.5, 1.425e-3, 2e-4)
        for dt in (torch.float32, torch.float64):
            z = (torch.rand(120, 90, generator=g, dtype=torch.float64) * 7).to(dt)
            z[::5, ::3] = 0
            z.view(-1)[:K] = zk.to(dt)
            a = nm(z)
            assert a.shape == z.shape and a.dtype == dt
            assert torch.equal(a, nm.nu(z) * sigma_model(z, nm.sigma_a, nm.sigma_0))


def test_edge_components_number_the_components_as_scipy(monkeypatch):
    """rings.edge_components (compiled union-find on the CPU) gives scipy's connected components,
    numbered alike (by each component's lowest node), on random graphs with isolated nodes, repeated
    edges and chains; the fallback (scipy) gives the same."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from env3d_torch.segmentation import rings as rk

    rng = np.random.default_rng(0)
    for R, E in ((1, 0), (5, 0), (12, 6), (40, 30), (200, 150), (200, 400)):
        e0 = torch.from_numpy(rng.integers(0, R, E)).long()
        e1 = torch.from_numpy(rng.integers(0, R, E)).long()
        if E:
            e0[: E // 3] = e1[: E // 3]  # self loops ...
            e1[E // 3: E // 2] = e0[E // 3: E // 2] + 1  # ... and chains
            e1.clamp_(max=R - 1)
        nc_ref, comp_ref = connected_components(coo_matrix((np.ones(E), (e0.numpy(), e1.numpy())), shape=(R, R)), directed=False)
        nc, comp = rk.edge_components(e0, e1, R)
        assert nc == nc_ref and comp.dtype == torch.int64 and np.array_equal(comp.numpy(), comp_ref)
        monkeypatch.setattr(rk, "available", lambda: False)
        nc2, comp2 = rk.edge_components(e0, e1, R)
        monkeypatch.undo()
        assert nc2 == nc and torch.equal(comp2, comp)


def test_compiled_border_step_and_final_merge_equal_the_tensor_code(monkeypatch):
    """graph.border_step's compiled band sums (rings._border_step_kernel) and graph.merge_segments'
    compiled round (the pairs mapped through their original edges, pairs of edge -1 skipped) give
    the tensor code's results: a door 2 cm before its carcass at 2 m (Kinect noise) is a step, two
    parts of one plane are none, and the merge's id map is the same."""
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.graph import border_step, merge_segments, _gap_pairs
    from env3d_torch.segmentation.grg import GRGParams

    if not rk.available():
        pytest.skip("numba not importable")
    f = 500.0
    noise = lambda zz: 1.425e-3 * zz * zz  # noqa: E731
    door = ((0, 0, -1.0), 2.0, lambda x: (x[..., 0] <= 0.12) & (np.abs(x[..., 1]) < 0.25), 0)
    carcass = ((0, 0, -1.0), 2.02, lambda x: (x[..., 0] > 0.12) & (np.abs(x[..., 1]) < 0.25), 1)
    z, K, lab = _cast(160, 200, f, [door, carcass, ((0, 0, -1.0), 3.0, None, 2)])
    fr = _frames(_kinect(z, 0), K)
    P = (env3d_torch.unproject(fr) * fr.valid)[0]
    V = fr.valid[0, 0]
    L = torch.where(V, torch.from_numpy(lab.astype(np.int64)), torch.full(V.shape, -1, dtype=torch.long))
    L[:, :50][L[:, :50] == 2] = 3  # the wall in two parts: one plane
    models = _planes_as_models(L, P, (0, 1, 2, 3))
    Pf, Lf = P.reshape(3, -1), L.reshape(-1)
    pa, pb = _gap_pairs(L, 1)
    lo, hi = torch.minimum(Lf[pa], Lf[pb]), torch.maximum(Lf[pa], Lf[pb])
    uk, inv = torch.unique(lo * 4 + hi, return_inverse=True)
    E = int(uk.numel())
    inv = torch.where(torch.rand(inv.shape, generator=torch.Generator().manual_seed(0)) < 0.1, torch.full_like(inv, -1), inv)
    lut = torch.arange(4)
    tol = torch.full((E,), 2.5 * float(noise(torch.tensor(2.0))), dtype=torch.float64)
    a = border_step(Pf, Lf, lut, pa, pb, inv, E, models.n, models.d, Pf.shape[1], 3, tol)
    monkeypatch.setattr(rk, "available", lambda: False)
    b = border_step(Pf, Lf, lut, pa, pb, inv, E, models.n, models.d, Pf.shape[1], 3, tol)
    monkeypatch.undo()
    assert torch.equal(a, b)
    edges = {(int(k) // 4, int(k) % 4): bool(s) for k, s in zip(uk, a)}
    assert edges[(0, 1)] and not edges[(2, 3)]  # the door's step; the wall's two parts are one face
    sig = noise(P[2])
    jump = 8.0 * P[2] / f + 6.0 * sig
    luts = []
    for avail in (True, False):
        monkeypatch.setattr(rk, "available", lambda avail=avail: avail)
        luts.append(merge_segments(L, _planes_as_models(L, P, (0, 1, 2, 3)), P, sig, jump, noise, GRGParams()))
    assert torch.equal(luts[0], luts[1])
    assert int(luts[0][2]) == int(luts[0][3]) and int(luts[0][0]) != int(luts[0][1])
    # the compiled pair selection (rings._plane_pairs_kernel) = _gap_pairs and the merge's filter
    for is_pl, first_new in ((torch.ones(4, dtype=torch.bool), 0), (torch.tensor([True, False, True, True]), 3)):
        qa, qb = rk._plane_pairs_kernel(Lf.numpy(), Pf[2].numpy(), jump.reshape(-1).numpy(), is_pl.numpy(), first_new, *L.shape)
        la, lb = Lf[pa], Lf[pb]
        m = (torch.maximum(la, lb) >= first_new) & is_pl[la] & is_pl[lb] & ((Pf[2][pa] - Pf[2][pb]).abs() <= jump.reshape(-1)[pa])
        assert np.array_equal(qa, pa[m].numpy()) and np.array_equal(qb, pb[m].numpy()) and qa.size > 20


def test_compiled_cell_merge_equals_the_tensor_rounds(monkeypatch):
    """graph.merge_cell_regions compiled (fits_jit._cell_merge_kernel: the rounds, edge tests,
    chain test, mutual-best pairs and relabelling in one pass) gives the tensor rounds' block labels
    on the cell grids of a noisy synthetic kitchen (near and far: many regions and merges)."""
    from env3d_torch.segmentation import graph, fits_jit
    from env3d_torch.data.synthetic import make_preset, render, structured_light_noise

    if not fits_jit.available():
        pytest.skip("numba not importable")
    orig = graph.merge_cell_regions
    seen = []

    def both(Lc, ms, cmu, sig_c, noise, prm, max_rounds=8):
        a = orig(Lc, ms, cmu, sig_c, noise, prm, max_rounds)
        with monkeypatch.context() as mp:
            mp.setattr(fits_jit, "available", lambda: False)
            b = orig(Lc, ms, cmu, sig_c, noise, prm, max_rounds)
        assert a.dtype == b.dtype == torch.int64 and torch.equal(a, b)
        seen.append((int(Lc.max()) + 1, int(a.max()) + 1))
        return a

    monkeypatch.setattr(graph, "merge_cell_regions", both)
    for view in ("near", "far"):
        r = render(make_preset("kitchen", view, seed=0), H=240, W=320)
        depth = structured_light_noise(r.depth, torch.Generator().manual_seed(0), normals=r.normals, points=r.points)
        segment(r.frames(depth=depth))
    assert seen and sum(a - b for a, b in seen) > 5  # regions were merged


def test_model_table_rows_added_later_equal_the_eager_table():
    """grg._Models: rows added on the CPU (kept as numbers, appended at the next field access) give
    the table of the eager concatenation (the non-CPU path): the same values and dtypes, the
    argument's value at the time of the call, in-place writes through a field kept, ``extend`` and
    ``len`` counting the pending rows."""
    from env3d_torch.segmentation.grg import _Models, PLANE, CYL, _MODEL_FIELDS

    g = torch.Generator().manual_seed(0)
    f64 = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    rows = [(PLANE if i % 2 else CYL, f64(3), f64(()), f64(3), f64(()), f64(()).abs(), f64(3), f64(3, 3), f64(()).abs()) for i in range(5)]
    lazy, eager = _Models(torch.device("cpu")), _Models(torch.device("cpu"))
    for i, row in enumerate(rows):
        n = row[1].clone()
        assert lazy.add(row[0], n, *row[2:]) == i
        n.zero_()  # a later change of the argument does not reach the table
    for row in rows:  # the eager concatenation by hand (add's path off the CPU)
        t = eager._t
        t["type"] = torch.cat([t["type"], torch.tensor([row[0]])])
        for k, v in zip(_MODEL_FIELDS[1:], row[1:]):
            t[k] = torch.cat([t[k], v.reshape(1, *t[k].shape[1:])])
    assert len(lazy) == 5 and len(lazy._pending) == 5
    for k in _MODEL_FIELDS:
        a, b = getattr(lazy, k), eager._t[k]
        assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b), k
    assert not lazy._pending
    lazy.m0[1] = 7.0  # in place through the field
    lazy.add(PLANE, *rows[0][1:])
    assert float(lazy.m0[1]) == 7.0 and len(lazy) == 6
    other = _Models(torch.device("cpu"))
    other.add(CYL, *rows[2][1:])
    assert lazy.extend(other) == 6 and len(lazy) == 7 and int(lazy.type[6]) == CYL
    assert torch.equal(lazy.n[6], rows[2][1]) and torch.equal(lazy.n[5], rows[0][1])


def test_compiled_largest_inlier_set_is_opencvs():
    """fits_jit._largest_set_kernel (union-find over the inliers) picks the set that OpenCV's
    4-connected components and the largest-label rule pick: random sparse and dense inlier masks,
    and masks of equal-sized sets (the first in raster order wins)."""
    import cv2
    from env3d_torch.segmentation import fits_jit as fj

    if not fj.available():
        pytest.skip("numba not importable")
    rng = np.random.default_rng(0)
    W = 37
    masks = [rng.random((23, W)) < p for p in (0.3, 0.5, 0.6, 0.8)]
    tie = np.zeros((9, W), bool)
    tie[1:4, 2:6] = tie[5:8, 20:24] = tie[1:4, 30:34] = True  # three 12-pixel sets
    masks.append(tie)
    for mk in masks:
        rr, cc = np.nonzero(mk)
        rem = (rr * W + cc).astype(np.int64)  # raster order
        pos = np.arange(rem.size, dtype=np.int64)
        Pf = rng.random((3, mk.size)).astype(np.float32)
        sg = rng.random(mk.size)
        comp, pos_sel, m0, s1, s2, med = fj._largest_set_kernel(rr.astype(np.int64), cc.astype(np.int64), mk.shape[0], W, pos, rem, Pf, sg)
        nc, lab = cv2.connectedComponents(mk.astype(np.uint8), connectivity=4)
        cnt = np.bincount(lab[rr, cc], minlength=nc)
        big = 1 + int(np.argmax(cnt[1:]))  # the first of equal maxima
        want = rem[lab[rr, cc] == big]
        assert np.array_equal(comp, want) and m0 == want.size
        assert np.allclose(s1, Pf[:, want].astype(np.float64).sum(1))
        assert med == np.sort(sg[want])[(want.size - 1) // 2]
    assert np.array_equal(comp, np.flatnonzero(tie.reshape(-1) & (np.arange(tie.size) // W < 4) & (np.arange(tie.size) % W < 6)))


def test_compiled_final_merge_equals_the_tensor_rounds(monkeypatch):
    """graph.merge_segments compiled (fits_jit._final_merge_kernel: edge tests, smooth and step
    tests of the border pairs, chain test, mutual-best pairs, model updates) gives the tensor
    rounds' id map and model table (to float rounding: the compiled square roots are correctly
    rounded, torch's may differ in the last bit) on the synthetic kitchen and cupboard, near and
    far, in the full and the planes-only mode."""
    from env3d_torch.segmentation import graph, fits_jit
    from env3d_torch.segmentation.grg import _Models, _MODEL_FIELDS
    from env3d_torch.data.synthetic import make_preset, render, structured_light_noise

    if not fits_jit.available():
        pytest.skip("numba not importable")
    orig = graph.merge_segments
    merged = []

    def both(L, models, P, sig, jump, noise, prm, **kw):
        twin = _Models(models.dev)
        for k in _MODEL_FIELDS:
            setattr(twin, k, getattr(models, k).clone())
        a = orig(L, models, P, sig, jump, noise, prm, **kw)
        b = orig(L, twin, P, sig, jump, lambda z: noise(z), prm, **kw)  # not a NoiseModel: the tensor rounds
        assert a.dtype == b.dtype == torch.int64 and torch.equal(a, b)
        for k in _MODEL_FIELDS:
            x, y = getattr(models, k), getattr(twin, k)
            assert x.shape == y.shape and torch.allclose(x, y, rtol=1e-12, atol=1e-15), k
        merged.append(int((a != torch.arange(a.numel())).sum()))
        return a

    monkeypatch.setattr(graph, "merge_segments", both)
    for name, view, mode in (("kitchen", "near", "full"), ("kitchen", "far", "planes"), ("cupboard", "far", "full")):
        r = render(make_preset(name, view, seed=0), H=240, W=320)
        depth = structured_light_noise(r.depth, torch.Generator().manual_seed(0), normals=r.normals, points=r.points)
        segment(r.frames(depth=depth), mode=mode)
    assert len(merged) == 3 and sum(merged) > 3  # segments were merged


def test_compiled_component_statistics_are_opencvs():
    """rings._free_components_kernel gives cv2.connectedComponentsWithStats' labels and statistics
    (left, top, width, height, area of every component; the background row is not filled), and
    cv2.connectedComponents' labels are those of connectedComponentsWithStats."""
    import cv2
    from env3d_torch.segmentation import rings as rk

    if not rk.available():
        pytest.skip("numba not importable")
    rng = np.random.default_rng(0)
    for p, sh in ((0.5, (48, 64)), (0.6, (120, 97)), (0.7, (31, 40))):
        m = cv2.morphologyEx((rng.random(sh) < p).astype(np.uint8), cv2.MORPH_OPEN, np.ones((2, 2), np.uint8))
        n1, l1, st1, _ = cv2.connectedComponentsWithStats(m, connectivity=4)
        n2, l2 = cv2.connectedComponents(m, connectivity=4)
        assert n1 == n2 > 2 and np.array_equal(l1, l2)
        H, W = sh
        n3, l3, st2 = rk._free_components_kernel(np.flatnonzero(m), np.zeros(H * W, np.float32), np.ones(H * W, np.float32),
                                                 np.full(H * W, -1, np.int64), H, W, np.zeros((3, H * W), np.float32),
                                                 np.zeros(H * W, np.float32), 1)[:3]
        assert n3 == n1 and np.array_equal(l3.reshape(sh), l1)
        assert st2.dtype == np.int32 and np.array_equal(st1[1:], st2[1:])


def test_compiled_component_normals_equal_the_tensor_ones(monkeypatch):
    """classify._component_normals compiled (rings._component_normals_kernel) gives the tensor
    code's normals (float32 points, to float rounding) and the same pixel selection: a noisy crease
    cut into two components, pixels near the image border and the component borders included."""
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.classify import _component_normals

    if not rk.available():
        pytest.skip("numba not importable")
    P, V, L, pl1, pl2, g = _crease_points(9)
    H, W = V.shape
    comp = (L + 1).reshape(-1).to(torch.int32)
    idx = torch.nonzero(comp == 1).squeeze(1)
    a = _component_normals(P.reshape(3, -1), comp, idx, H, W)
    monkeypatch.setattr(rk, "available", lambda: False)
    b = _component_normals(P.reshape(3, -1), comp, idx, H, W).to(torch.float64)
    assert a.dtype == torch.float64 and a.shape == b.shape and a.shape[0] > 100
    assert torch.allclose(a, b, atol=1e-6)
    n1 = torch.tensor(pl1[0], dtype=torch.float64)
    assert float((a @ (n1 / n1.norm())).abs().median()) > 0.9  # the face's normal


def test_compiled_quadric_moments_equal_the_tensor_ones(monkeypatch):
    """classify.quadric_test's normal equations compiled (rings._quadric_uvw_moments_kernel, the
    local coordinates on the fly) give the tensor code's fit: a cylinder patch and a plane patch
    (curvatures, residual sums and the axis direction to float rounding)."""
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.classify import quadric_test
    from env3d_torch.segmentation.grg import plane_from_moments
    from env3d_torch.segmentation.classify import _bin_moments

    if not rk.available():
        pytest.skip("numba not importable")
    g = torch.Generator().manual_seed(3)
    t = torch.rand(400, generator=g, dtype=torch.float64) * 1.2 - 0.6
    h = torch.rand(400, generator=g, dtype=torch.float64) * 0.3
    cyl = torch.stack([0.1 * torch.sin(t), h, 1.5 - 0.1 * torch.cos(t)])  # radius 10 cm, axis y
    pla = torch.stack([t * 0.2, h, 1.2 + 0.1 * t])
    pts = torch.cat([cyl, pla], 1) + 1e-4 * torch.randn(3, 800, generator=g, dtype=torch.float64)
    cid = torch.cat([torch.zeros(400, dtype=torch.long), torch.ones(400, dtype=torch.long)])
    pn, _, pmu, _ = plane_from_moments(*_bin_moments(cid, pts, 2))
    a = quadric_test(cid, pts, 2, pn, pmu)
    monkeypatch.setattr(rk, "available", lambda: False)
    b = quadric_test(cid, pts, 2, pn, pmu)
    for x, y in zip(a, b):
        assert torch.allclose(x, y, rtol=1e-7, atol=1e-12)
    assert abs(float(a[2][0, 1].abs()) - 10.0) < 1.0 and float(a[2][1].abs().max()) < 1.0  # 1/r on the cylinder, ~0 on the plane
    assert abs(float(a[3][0, 1])) > 0.99  # the cylinder's zero-curvature direction: its axis (y)



def test_strip_merge_spans_arc_and_normals():
    """The strip merge's geometric consistency test: the points' arc about an axis (trimmed
    ``angular_coverage``) and the strips' normal span perpendicular to it, on exact cylinder
    geometry (radial normals span the arc)."""
    from env3d_torch.primitives.cylinder import angular_coverage
    from env3d_torch.segmentation.classify import _strip_normals_span

    a = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    o = torch.tensor([0.2, 0.0, 1.5], dtype=torch.float64)
    t = torch.linspace(-math.radians(60), math.radians(60), 2001, dtype=torch.float64) + 3.0  # across +-180 deg
    h = torch.linspace(-0.2, 0.2, 2001, dtype=torch.float64)
    pts = o + torch.stack([0.3 * torch.cos(t), h, 0.3 * torch.sin(t)], 1)
    assert abs(float(angular_coverage(pts, a * 2.0, o, trim=0.02)) - 0.96 * math.radians(120)) < math.radians(0.5)  # 2-98 % of 120 deg
    ts = torch.tensor([-50.0, -10.0, 30.0, 50.0], dtype=torch.float64).deg2rad() + 3.0  # four strips' radial normals
    nrm = torch.stack([torch.cos(ts), 0.1 * torch.ones_like(ts), torch.sin(ts)], 1)  # a tilt along the axis is ignored
    assert abs(_strip_normals_span(nrm, a) - math.radians(100)) < 1e-9


def test_piecewise_planar_box_face_is_no_cylinder():
    """Office far, layout seed 2: a box face on the desk with a sliver of its grazing top face is one
    component of the curved stage; one plane covers it but for a remainder too small for a second
    plane, so the piecewise-planar explanation wins (it was one "cylinder" of both faces)."""
    from env3d_torch.data.synthetic import make_preset, render, structured_light_noise

    r = render(make_preset("office", "far", seed=2), H=480, W=640)
    depth = structured_light_noise(r.depth, torch.Generator().manual_seed(2), normals=r.normals, points=r.points)
    res = segment(r.frames(depth=depth))[0]
    face = r.instance[0] == 42
    sid, cover, purity = _best(res.labels, face)
    assert res.by_id(sid).cls == SurfaceClass.PLANE and cover > 0.6, (res.by_id(sid).cls, cover)
    held = torch.unique(res.labels[face & (res.labels >= 0)])
    assert all(res.by_id(int(s)).cls != SurfaceClass.CYLINDER for s in held)


def test_real_crease_is_no_wide_cylinder():
    """TUM fr1_rpy frame 390 (real Kinect): planar strips of a crease were merged into a 1.8 m
    "cylinder" whose points cover 10 deg about its axis while the strips' normals turn 84 deg; the
    strip merge's span test rejects it (skips without the data)."""
    from PIL import Image

    root = env3d_torch.data_root() / "tum_fr1_rpy"
    if not (root / "depth.txt").exists():
        pytest.skip(f"data missing: {root / 'depth.txt'}")
    lines = [ln.split() for ln in (root / "depth.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    K = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]], np.float32)
    fr = Frames.from_depth((np.asarray(Image.open(root / lines[390][1]), np.float32) / 5000.0)[None], K[None])
    res = segment(fr)[0]
    assert all(float(s.params["radius"]) < 1.0 for s in res.segments if s.cls == SurfaceClass.CYLINDER)


def test_cylinder_whose_refit_runs_flat_is_no_cylinder(monkeypatch):
    """The curved stage refits an accepted cylinder over all its pixels; a refit that leaves the
    plausible radii (a nearly flat patch: the radius runs off to tens of metres, as on TUM frame
    100) is no cylinder. Forced here by a refit that returns 1000x the radius."""
    from env3d_torch.segmentation import classify

    z, K, lab = can_scene()
    orig = classify.refine_cylinder
    calls = []

    def far(pts, a, o, r, iters=4):
        a2, o2, r2 = orig(pts, a, o, r, iters)
        calls.append(float(r2))
        return a2, o2, r2 * 1000

    monkeypatch.setattr(classify, "refine_cylinder", far)
    res = segment(_frames(z, K))[0]
    assert calls  # the refit was reached
    assert all(float(s.params["radius"]) < 2.0 for s in res.segments if s.cls == SurfaceClass.CYLINDER)
    can = torch.as_tensor(lab == 1)
    held = torch.unique(res.labels[can & (res.labels >= 0)])
    assert all(res.by_id(int(s)).cls != SurfaceClass.CYLINDER for s in held)


@pytest.mark.parametrize("frame", ["tum100", "pcl_five_people"])
def test_real_flat_patch_is_no_huge_cylinder(frame):
    """Real Kinect frames where the curved stage's refit ran a cylinder off to r = 55 m (TUM fr1_rpy
    100, 526 px) and 73 m (PCL ``five_people``, 742 px): no cylinder beyond the plausible radii
    (skips without the data)."""
    from PIL import Image

    root = env3d_torch.data_root()
    if frame == "tum100":
        d = root / "tum_fr1_rpy"
        if not (d / "depth.txt").exists():
            pytest.skip(f"data missing: {d / 'depth.txt'}")
        lines = [ln.split() for ln in (d / "depth.txt").read_text().splitlines() if ln and not ln.startswith("#")]
        K = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]], np.float32)
        fr = Frames.from_depth((np.asarray(Image.open(d / lines[100][1]), np.float32) / 5000.0)[None], K[None])
    else:
        pcd = root / "pcl_organized" / "five_people.pcd"
        if not pcd.exists():
            pytest.skip(f"data missing: {pcd}")
        fr = Frames.from_files([pcd], torch.tensor([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]]))
    res = segment(fr)[0]
    assert all(float(s.params["radius"]) < 2.0 for s in res.segments if s.cls == SurfaceClass.CYLINDER)


def test_cylinder_sagitta_test_exact_arcs():
    """``classify._bulges``: the visible arc's sagitta ``r (1 - cos(arc/2))`` (2-98 % of the points,
    at most a half turn) against ``cyl_sagitta`` noise bounds, on exact arcs."""
    from types import SimpleNamespace

    from env3d_torch.segmentation.classify import _bulges

    a = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    o = torch.tensor([0.1, 0.0, 2.0], dtype=torch.float64)

    def arc(r, deg, n=4001):
        t = torch.linspace(-math.radians(deg) / 2, math.radians(deg) / 2, n, dtype=torch.float64) - math.pi / 2
        h = torch.linspace(-0.1, 0.1, n, dtype=torch.float64)
        return o + torch.stack([r * torch.cos(t), h, r * torch.sin(t)], 1)

    prm = SimpleNamespace(cyl_sagitta=2.0)
    pk = arc(0.3, 24.0)  # sagitta of 96 % of 24 deg: 0.3 (1 - cos 11.52 deg) = 6.0 mm
    sag = 0.3 * (1 - math.cos(math.radians(0.96 * 24.0) / 2))
    assert _bulges(pk, a, o, 0.3, sag / 2.0 * 0.99, prm)
    assert not _bulges(pk, a, o, 0.3, sag / 2.0 * 1.01, prm)
    assert _bulges(pk, a, o, 0.3, 1.0, SimpleNamespace(cyl_sagitta=0.0))  # 0 = off
    # more than a half turn: the sagitta is the radius
    assert _bulges(arc(0.05, 300.0), a, o, 0.05, 0.0249, prm) and not _bulges(arc(0.05, 300.0), a, o, 0.05, 0.0251, prm)


def test_grazing_shelf_edge_is_no_cylinder():
    """Cupboard far, layout seed 2: a grazing shelf top (cos 0.18) and its 2-row front edge were
    merged from planar strips into one r = 0.5 m "cylinder" whose 24 deg arc bulges 1.2 noise
    bounds; the sagitta test keeps them planes, and the front edge is found."""
    from env3d_torch.data.synthetic import make_preset, render, structured_light_noise

    r = render(make_preset("cupboard", "far", seed=2), H=480, W=640)
    depth = structured_light_noise(r.depth, torch.Generator().manual_seed(2), normals=r.normals, points=r.points)
    res = segment(r.frames(depth=depth))[0]
    for inst in (28, 30):
        face = r.instance[0] == inst
        held = torch.unique(res.labels[face & (res.labels >= 0)])
        assert held.numel() and all(res.by_id(int(s)).cls == SurfaceClass.PLANE for s in held), inst
    sid, cover, _ = _best(res.labels, r.instance[0] == 30)
    assert res.by_id(sid).cls == SurfaceClass.PLANE and cover > 0.8, cover


def test_far_thin_cylinder_grown_as_one_plane_becomes_a_cylinder():
    """Kitchen far, layout seed 0: a can of r = 4.4 cm at 2.2 m (structured-light noise ~8 mm) passes
    the block stage as planar and grows into one plane segment whose RMS is well above the noise;
    ``classify.curved_plane_segments`` tests it as a cylinder (it was a plane)."""
    from env3d_torch.data.synthetic import gt_segments, make_preset, render, structured_light_noise

    r = render(make_preset("kitchen", "far", seed=0), H=480, W=640)
    depth = structured_light_noise(r.depth, torch.Generator().manual_seed(0), normals=r.normals, points=r.points)
    res = segment(r.frames(depth=depth))[0]
    gt = {g.id: g for g in gt_segments(r, 0)}[48]
    sid, cover, purity = _best(res.labels, (r.instance[0] == 48).reshape(res.labels.shape))
    sg = res.by_id(sid)
    assert sg.cls == SurfaceClass.CYLINDER and cover > 0.8 and purity > 0.9, (sg.cls, cover, purity)
    assert abs(float(sg.params["radius"]) - float(gt.params["radius"])) < 0.01
    assert _angle(sg.params["axis"].numpy(), gt.params["axis"].numpy()) < 10.0


def test_rough_plane_is_no_cylinder():
    """A wall whose roughness is 3x the noise model's (a plane segment with a high RMS, the candidates
    of ``curved_plane_segments``) stays a plane: no quadric or cylinder explains it better."""
    z, K, lab = _cast(240, 320, 300.0, [((0.2, 0.0, -1.0), 2.0, None, 0)], noise=0.0)
    g = torch.Generator().manual_seed(5)
    zt = torch.as_tensor(z)
    zt = zt + 3.0 * (2e-4 + 1.425e-3 * zt * zt) * torch.randn(zt.shape, generator=g, dtype=zt.dtype)
    res = segment(_frames(zt.numpy(), K))[0]
    assert not any(s.cls == SurfaceClass.CYLINDER for s in res.segments)
    sid, cover, _ = _best(res.labels, lab == 0)
    assert res.by_id(sid).cls == SurfaceClass.PLANE and cover > 0.8


def test_sphere_fit_exact_and_far_ball_is_no_cylinder():
    """``classify.sphere_fit`` recovers an exact sphere; on table far (layout seeds 0 and 1) a ball of
    r ~ 4 cm at 2.3 m, which a cylinder explains within the Kinect noise, is fitted clearly better by a
    sphere and is no cylinder (it was one on both seeds)."""
    from env3d_torch.data.synthetic import gt_segments, make_preset, render, structured_light_noise
    from env3d_torch.segmentation.classify import sphere_fit

    g = torch.Generator().manual_seed(0)
    d = torch.randn(500, 3, generator=g, dtype=torch.float64)
    d = d[d[:, 2] < 0]  # the half facing the camera
    c, R, rms = sphere_fit(torch.tensor([0.1, -0.2, 2.0], dtype=torch.float64) + 0.05 * d / d.norm(dim=1, keepdim=True))
    assert torch.allclose(c, torch.tensor([0.1, -0.2, 2.0], dtype=torch.float64), atol=1e-9) and abs(float(R) - 0.05) < 1e-9 and float(rms) < 1e-9
    for seed in (0, 1):
        r = render(make_preset("table", "far", seed=seed), H=480, W=640)
        depth = structured_light_noise(r.depth, torch.Generator().manual_seed(seed), normals=r.normals, points=r.points)
        res = segment(r.frames(depth=depth))[0]
        ball = [q.id for q in gt_segments(r, 0) if q.extra["kind"] == "sphere"]
        assert len(ball) == 1
        held = torch.unique(res.labels[(r.instance[0] == ball[0]) & (res.labels >= 0)])
        assert held.numel() and all(res.by_id(int(s)).cls != SurfaceClass.CYLINDER for s in held), seed


def test_compiled_sphere_fit_and_normal_ratios_equal_the_torch_ones(monkeypatch):
    """fits_jit._sphere_fit_kernel (normal equations) and _normal_ratios_kernel (closed-form 3x3
    eigenvalues) against the torch forms of classify.sphere_fit (QR least squares) and
    classify_normals (LAPACK eigh): noisy caps of a ball and of a cylinder, a noisy plane's normals
    and a cylinder's; the values to float rounding, the same classes."""
    from env3d_torch.segmentation import classify as C, fits_jit

    if not fits_jit.available():
        pytest.skip("numba not importable")
    g = torch.Generator().manual_seed(5)
    d = torch.randn(3000, 3, generator=g, dtype=torch.float64)
    d = d[d[:, 2] < -0.3]
    caps = [torch.tensor([0.2, 0.1, 1.8], dtype=torch.float64) + 0.06 * d / d.norm(dim=1, keepdim=True)
            + 1e-3 * torch.randn(d.shape[0], 3, generator=g, dtype=torch.float64)]
    t = torch.rand(2000, generator=g, dtype=torch.float64) * 2.0 - 1.0
    h = torch.rand(2000, generator=g, dtype=torch.float64) * 0.3
    caps.append(torch.stack([0.05 * torch.sin(t), h, 1.5 - 0.05 * torch.cos(t)], 1)
                + 5e-4 * torch.randn(2000, 3, generator=g, dtype=torch.float64))
    nrm = [torch.nn.functional.normalize(torch.tensor([0.1, -0.2, -1.0], dtype=torch.float64)
                                         + 0.02 * torch.randn(800, 3, generator=g, dtype=torch.float64), dim=1),
           torch.stack([torch.sin(t), 0.01 * torch.randn(2000, generator=g, dtype=torch.float64), -torch.cos(t)], 1)]
    a = [C.sphere_fit(p) for p in caps] + [C.classify_normals(n) for n in nrm]
    monkeypatch.setattr(fits_jit, "available", lambda: False)
    b = [C.sphere_fit(p) for p in caps] + [C.classify_normals(n) for n in nrm]
    for (c1, r1, e1), (c2, r2, e2) in zip(a[:2], b[:2]):
        assert torch.allclose(c1, c2, atol=1e-10) and abs(float(r1) - float(r2)) < 1e-10
        assert abs(float(e1) - float(e2)) < 1e-10 * max(float(e2), 1e-6)
    assert float(a[0][2]) < 1.5e-3 and abs(float(a[0][1]) - 0.06) < 1e-3  # the ball's cap is a sphere
    assert [x[0] for x in a[2:]] == [x[0] for x in b[2:]] == [0, 1]  # plane, cylinder
    for (_, ia), (_, ib) in zip(a[2:], b[2:]):
        for k in ("ratio_plane", "ratio_cyl"):
            assert abs(ia[k] - ib[k]) <= 1e-9 * max(abs(ib[k]), 1e-3), (k, ia[k], ib[k])


def test_profile_chi2_circle_against_a_square_corner():
    """``classify._profile_chi2`` on exact geometry with 3 mm noise: an arc of a circle leaves no
    pattern along the arc (chi^2 ~ its 8 degrees of freedom); the corner of a square leg (two faces
    at 90 deg, 2 cm each) fitted by its best cylinder leaves a systematic one (far above the limit)."""
    from env3d_torch.segmentation.classify import _PROFILE_CHI2, _profile_chi2, refine_cylinder

    g = torch.Generator().manual_seed(3)
    a = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    o = torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64)
    n = 3000
    h = torch.rand(n, generator=g, dtype=torch.float64) * 0.3
    t = (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * math.radians(150) - math.pi / 2  # facing the camera
    circ = o + torch.stack([0.03 * torch.cos(t), h, 0.03 * torch.sin(t)], 1)
    circ = circ + 0.003 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    a1, o1, r1 = refine_cylinder(circ, a, o, torch.tensor(0.03, dtype=torch.float64))
    assert _profile_chi2(circ, a1, o1, r1) < 30.0
    s = (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * 0.04  # along the two faces
    x = s / math.sqrt(2)
    z = s.abs() / math.sqrt(2)  # a right-angle edge pointing at the camera
    sq = torch.stack([x, h, 2.0 - 0.02 + z], 1) + 0.003 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    a2, o2, r2 = refine_cylinder(sq, a, o, torch.tensor(0.03, dtype=torch.float64))
    assert _profile_chi2(sq, a2, o2, r2) > _PROFILE_CHI2
    assert _profile_chi2(circ[:20], a1, o1, r1) == 0.0  # too few points for 8 bins


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_far_cans_are_cylinders_and_square_legs_are_not(seed):
    """Table far (cans of r ~ 4 cm and square legs at ~2 m, structured-light noise): the retest of rough
    plane segments (``curved_plane_segments``: the noise-aware convexity and the circular-profile
    test, a convexity share of at most ``cyl_share``) makes cans cylinders (seed 0: two, seed 2: three
    that were planes) and never a box face: the segment holding most of a box face (>= 150 px) is no
    cylinder."""
    from env3d_torch.data.synthetic import gt_segments, make_preset, render, structured_light_noise

    r = render(make_preset("table", "far", seed=seed), H=480, W=640)
    depth = structured_light_noise(r.depth, torch.Generator().manual_seed(seed), normals=r.normals, points=r.points)
    res = segment(r.frames(depth=depth))[0]
    gts = gt_segments(r, 0)
    inst = r.instance[0].reshape(res.labels.shape)
    for g in gts:
        if g.extra["kind"] == "box_face" and int((inst == g.id).sum()) >= 150:
            sid, _, _ = _best(res.labels, inst == g.id)
            assert sid < 0 or res.by_id(sid).cls != SurfaceClass.CYLINDER, (seed, g.id)
    for gid in {0: (33, 36), 1: (), 2: (33, 39, 45)}[seed]:
        g = next(q for q in gts if q.id == gid)
        sid, cover, _ = _best(res.labels, inst == gid)
        sg = res.by_id(sid)
        assert sg.cls == SurfaceClass.CYLINDER and cover > 0.7, (gid, sg.cls, cover)
        assert abs(float(sg.params["radius"]) - float(g.params["radius"])) < 0.01, gid


@pytest.mark.parametrize("seed", [0, 2])
def test_far_ball_grown_as_one_plane_is_other(seed):
    """Table far: a ball of r ~ 4 cm at 2.3 m that the block stage grew as one plane segment; the
    retest of rough plane segments finds a sphere that explains it clearly better than a cylinder
    (and so than the plane): "other", as the curved stage's doubly curved surfaces (it was a plane)."""
    from env3d_torch.data.synthetic import gt_segments, make_preset, render, structured_light_noise

    r = render(make_preset("table", "far", seed=seed), H=480, W=640)
    depth = structured_light_noise(r.depth, torch.Generator().manual_seed(seed), normals=r.normals, points=r.points)
    res = segment(r.frames(depth=depth))[0]
    ball = next(q.id for q in gt_segments(r, 0) if q.extra["kind"] == "sphere")
    sid, cover, _ = _best(res.labels, r.instance[0] == ball)
    assert res.by_id(sid).cls == SurfaceClass.OTHER and cover > 0.7, (res.by_id(sid).cls, cover)


def test_segment_docstring_gives_the_defaults():
    """Every ``name`` (unit, value) default that ``segment()``'s docstring quotes is the default of
    :data:`DEFAULTS` (the docstring had gone stale for ``s_min_plane`` and ``cell``)."""
    import re

    doc = " ".join(segment.__doc__.split())
    quoted = re.findall(r"``(\w+)`` \((?:[^(),]*?, )?(-?[0-9][0-9.e-]*)\b", doc)
    checked = 0
    for name, value in quoted:
        if name in DEFAULTS and not isinstance(DEFAULTS[name], bool) and isinstance(DEFAULTS[name], (int, float)):
            assert math.isclose(float(value), float(DEFAULTS[name]), rel_tol=1e-9), (name, value, DEFAULTS[name])
            checked += 1
    assert checked >= 12, quoted
