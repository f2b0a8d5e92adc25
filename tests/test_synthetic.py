"""Synthetic labelled scenes: exact geometry, labels, sensors, trajectories."""
import math

import numpy as np
import pytest
import torch

from env3d_torch import Frames, SurfaceClass, unproject
from env3d_torch.data.synthetic import (
    PRESETS, Box, Cylinder, Plane, Rect, Rendered, Scene, Sphere, default_K, look_at, make_preset, render,
    render_scene, render_sequence, structured_light_noise, tof_sensor, trajectory,
)

H, W = 60, 80


def _rand_pose(seed, ang=0.2, trans=0.1):
    g = np.random.default_rng(seed)
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(g.uniform(-ang, ang, 3)).as_matrix()
    T[:3, 3] = g.uniform(-trans, trans, 3)
    return torch.tensor(T)


def _rays_np(K, H, W):
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    K = np.asarray(K, np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)


def test_default_K():
    K = default_K()
    assert torch.allclose(K, torch.tensor([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]]))
    K2 = default_K(120, 160)
    assert abs(float(K2[0, 0]) - 131.25) < 1e-6 and abs(float(K2[0, 2]) - 79.5) < 1e-6 and abs(float(K2[1, 2]) - 59.5) < 1e-6


def test_plane_depth_exact():
    n_w = np.array([0.2, -0.3, -1.0]); n_w /= np.linalg.norm(n_w)
    d_w = 2.0
    sc = Scene([Plane(n_w, d_w)], H=H, W=W)
    for seed in range(3):
        T = _rand_pose(seed)
        r = render(sc, T_wc=T)
        Tn = T.numpy()
        # plane in the camera frame: n_c = R^T n_w, d_c = n_w . t + d_w
        n_c = Tn[:3, :3].T @ n_w
        d_c = n_w @ Tn[:3, 3] + d_w
        rays = _rays_np(r.K[0], H, W)
        z = -d_c / (rays @ n_c)
        z = np.where(z > 0, z, 0)
        assert np.abs(r.depth[0, 0].numpy() - z).max() < 1e-5
        assert r.valid.all()
        # exact normal towards the camera and exact params
        p = r.instances[0][0]["params"]
        nn = p["normal"].numpy()
        if d_c < 0:
            n_c, d_c = -n_c, -d_c
        assert np.allclose(nn, n_c, atol=1e-9) and abs(p["d"] - d_c) < 1e-9
        assert np.abs(r.normals[0].numpy().reshape(3, -1).T - n_c).max() < 1e-6
        assert ((r.normals * r.points).sum(1) < 0).all()
        assert r.surface_class.eq(int(SurfaceClass.PLANE)).all()


def test_cylinder_points_at_radius():
    base = torch.tensor([0.1, 0.4, 1.5], dtype=torch.float64)
    axis = torch.tensor([0.1, -1.0, 0.05], dtype=torch.float64)
    axis = axis / axis.norm()
    cyl = Cylinder(base, axis, 0.06, 0.5, caps=True)
    sc = Scene([Plane((0, 0, -1), 3.0), cyl], H=120, W=160)
    T = _rand_pose(3, ang=0.05, trans=0.02)
    r = render(sc, T_wc=T)
    m = r.instance[0] == 1  # the side (ids: plane 0, side 1, caps 2, 3)
    assert m.sum() > 100
    pts = unproject(r.frames())[0][:, m].double().T
    pw = pts @ T[:3, :3].T + T[:3, 3]
    q = pw - base
    rho = (q - (q @ axis)[:, None] * axis).norm(dim=1)
    assert (rho - 0.06).abs().max() < 1e-5
    s = q @ axis
    assert s.min() >= -1e-5 and s.max() <= 0.5 + 1e-5
    # exact normals: radial direction, rotated into the camera frame
    radial = q - (q @ axis)[:, None] * axis
    n_c = (radial / radial.norm(dim=1, keepdim=True)) @ T[:3, :3]
    n_r = r.normals[0][:, m].double().T
    sign = torch.sign((n_c * n_r).sum(1))
    assert (n_c * sign[:, None] - n_r).abs().max() < 1e-5
    par = r.instances[0][1]["params"]
    assert par["radius"] == pytest.approx(0.06) and par["height"] == (0.0, 0.5)
    assert torch.allclose(par["origin"], (base - T[:3, 3]) @ T[:3, :3], atol=1e-9)
    assert r.instances[0][1]["cls"] == SurfaceClass.CYLINDER
    assert (r.surface_class[0][m] != int(SurfaceClass.PLANE)).all()


def _numpy_trace(scene_desc, K, H, W):
    """Independent brute-force ray tracer for planes / spheres / rects: nearest analytic hit per pixel."""
    rays = _rays_np(K, H, W).reshape(-1, 3)
    best = np.full(len(rays), np.inf)
    lab = np.full(len(rays), -1)
    second = np.full(len(rays), np.inf)
    for i, (kind, a) in enumerate(scene_desc):
        with np.errstate(divide="ignore", invalid="ignore"):
            if kind == "plane":
                n, d = a
                t = -d / (rays @ n)
            elif kind == "rect":
                c, n, u, v, su, sv = a
                t = (n @ c) / (rays @ n)
                p = rays * t[:, None] - c
                t = np.where((np.abs(p @ u) <= su / 2) & (np.abs(p @ v) <= sv / 2), t, np.inf)
            else:
                c, rad = a
                A = (rays * rays).sum(1); B = -2 * rays @ c; C = c @ c - rad * rad
                disc = B * B - 4 * A * C
                t = np.where(disc >= 0, (-B - np.sqrt(np.maximum(disc, 0))) / (2 * A), np.inf)
        t = np.where((t > 1e-6) & np.isfinite(t), t, np.inf)
        second = np.where(t < best, best, np.minimum(second, t))
        lab = np.where(t < best, i, lab)
        best = np.minimum(best, t)
    return best.reshape(H, W), lab.reshape(H, W), second.reshape(H, W)


def test_labels_match_nearest_analytic_hit():
    desc = [("plane", (np.array([0, 0, -1.0]), 2.5)), ("plane", (np.array([0, -1.0, 0]), 0.8)),
            ("sphere", (np.array([0.2, 0.1, 1.6]), 0.25)),
            ("rect", (np.array([-0.3, -0.1, 1.2]), np.array([0, 0, -1.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), 0.4, 0.3))]
    prims = [Plane(desc[0][1][0], desc[0][1][1]), Plane(desc[1][1][0], desc[1][1][1]), Sphere(desc[2][1][0], 0.25),
             Rect(desc[3][1][0], desc[3][1][1], desc[3][1][2], (0.4, 0.3))]
    sc = Scene(prims, H=H, W=W)
    r = render(sc)
    z, lab, second = _numpy_trace(desc, r.K[0].numpy(), H, W)
    ok = (second - z) > 1e-6  # not a tie
    assert (r.instance[0].numpy()[ok] == lab[ok]).all()
    assert np.abs(r.depth[0, 0].numpy() - np.where(np.isfinite(z), z, 0))[ok].max() < 1e-5
    # sphere normals are exact
    m = r.instance[0] == 2
    c = torch.tensor(desc[2][1][0])
    n = (r.points[0][:, m].double().T - c) / 0.25
    assert (n + r.normals[0][:, m].double().T).abs().max() < 1e-5 or (n - r.normals[0][:, m].double().T).abs().max() < 1e-5
    assert set(r.instances[0]) == set(np.unique(lab[lab >= 0]).tolist())
    assert all(r.instances[0][i]["n_pixels"] == int((r.instance[0] == i).sum()) for i in r.instances[0])


def test_box_faces_and_groups():
    box = Box((0.0, 0.2, 1.5), (0.4, 0.3, 0.5), R=look_at((0, 0, 0), (0.3, 0.2, 1.0))[:3, :3])
    sc = Scene([Plane((0, 0, -1), 3.0), box], H=H, W=W, T_wc=look_at((0.6, -0.6, 0.2), (0, 0.2, 1.5)))
    r = render(sc)
    faces = [i for i in r.instances[0] if r.instances[0][i]["kind"] == "box_face"]
    assert 2 <= len(faces) <= 3  # a box shows at most 3 faces
    assert all(r.instances[0][i]["group"] == 1 for i in faces)
    assert set(r.group[0][r.instance[0] >= 1].unique().tolist()) == {1}
    # every box-face pixel lies on its face plane
    for i in faces:
        p = r.instances[0][i]["params"]
        m = r.instance[0] == i
        res = r.points[0][:, m].double().T @ p["normal"] + p["d"]
        assert res.abs().max() < 1e-5


def test_edges_at_creases_not_occlusions_and_corners():
    # room corner: floor, back wall, side wall; a floating rect in front (occlusion only)
    sc = Scene([Plane((0, 1, 0), 0.0), Plane((0, 0, 1), -2.0), Plane((1, 0, 0), 0.6),
                Rect((0.25, -1.0, 1.2), (0, 0, -1), (1, 0, 0), (0.3, 0.3))],
               H=120, W=160, T_wc=look_at((0.0, -1.0, 0.0), (-0.3, -0.5, 2.0)))
    r = render(sc, band_px=2)
    cls, inst = r.surface_class[0], r.instance[0]
    E, C = int(SurfaceClass.EDGE), int(SurfaceClass.CORNER)
    assert (cls == E).sum() > 50 and (cls == C).sum() > 0
    # pixels of the floating rect are never edge (only occlusion boundaries)
    assert not ((inst == 3) & ((cls == E) | (cls == C))).any()
    # background pixels next to the rect but far from any crease are not edges
    rect = (inst == 3).float()[None, None]
    ring = (torch.nn.functional.max_pool2d(rect, 3, 1, 1)[0, 0] > 0) & (inst == 1)
    assert ring.any() and (cls[ring] == int(SurfaceClass.PLANE)).float().mean() > 0.9
    # an edge pixel is next to a pixel of another (meeting) instance within the band
    assert torch.unique(inst[cls == C]).numel() >= 2
    r0 = render(sc, band_px=0)
    assert not ((r0.surface_class == E) | (r0.surface_class == C)).any()


def test_batch_equals_one_by_one_and_dtype():
    sc = make_preset("table", "near", seed=1, H=H, W=W)
    T = torch.stack([sc.T_wc, _rand_pose(5, 0.1, 0.05) @ sc.T_wc, _rand_pose(6, 0.1, 0.05) @ sc.T_wc])
    rb = render(sc, T_wc=T)
    for b in range(3):
        r1 = render(sc, T_wc=T[b])
        assert torch.equal(rb.depth[b], r1.depth[0])
        assert torch.equal(rb.instance[b], r1.instance[0])
        assert torch.equal(rb.surface_class[b], r1.surface_class[0])
        assert torch.allclose(rb.normals[b], r1.normals[0])
        assert rb.instances[b].keys() == r1.instances[0].keys()
    assert rb.depth.dtype == torch.float32 and rb.T_wc.dtype == torch.float64 and rb.instance.dtype == torch.int64
    r64 = render(sc, dtype=torch.float64)
    assert r64.depth.dtype == torch.float64 and r64.points.dtype == torch.float64
    assert render_scene is render and isinstance(rb, Rendered)
    f = rb.frames()
    assert isinstance(f, Frames) and f.depth.shape == (3, 1, H, W) and f.color.shape == (3, 3, H, W)
    assert torch.equal(rb[1].depth, rb.depth[1:2])
    assert torch.equal(rb.to("cpu").instance, rb.instance) and rb[-1].B == 1


def test_presets_near_far():
    for name in PRESETS:
        for view, lim in (("near", 1.8), ("far", 3.0)):
            for seed in (0, 1):
                sc = make_preset(name, view, seed=seed, H=48, W=64)
                r = render(sc, band_px=0)
                d = r.depth[r.valid]
                assert r.valid.float().mean() > 0.99
                assert float(d.max()) <= lim, (name, view, seed, float(d.max()))
                kinds = [v["cls"] for v in r.instances[0].values()]
                assert kinds.count(SurfaceClass.PLANE) >= 3, (name, view)
                assert kinds.count(SurfaceClass.CYLINDER) >= 1, (name, view, seed)
    a, b, c = (render(make_preset("table", "near", s, H=48, W=64)) for s in (0, 0, 1))
    assert torch.equal(a.depth, b.depth) and not torch.equal(a.depth, c.depth)
    # table cylinders have radii 3-8 cm
    sc = make_preset("table", "far", seed=2)
    radii = [p.radius for p in sc.primitives if isinstance(p, Cylinder)]
    assert radii and all(0.03 <= x <= 0.08 for x in radii)


def test_structured_light_noise_statistics_and_seed():
    sc = Scene([Plane((0, 0, -1), 2.0)], H=120, W=160)
    r = render(sc)
    g = torch.Generator().manual_seed(0)
    zn = structured_light_noise(r.depth, g)
    err = (zn - r.depth)[r.valid]
    sig = 1.425e-3 * 4
    assert abs(float(err.std()) / sig - 1) < 0.2 and abs(float(err.mean())) < 5e-4
    # quantised to 1/5000 m
    assert torch.allclose(zn * 5000, torch.round(zn * 5000), atol=1e-3)
    zn2 = structured_light_noise(r.depth, torch.Generator().manual_seed(0))
    assert torch.equal(zn, zn2)
    assert not torch.equal(zn, structured_light_noise(r.depth, torch.Generator().manual_seed(1)))
    assert torch.equal(structured_light_noise(torch.zeros(1, 1, 8, 8)), torch.zeros(1, 1, 8, 8))
    # disparity quantisation is coarser far away
    zd = structured_light_noise(r.depth, g, sigma_scale=0.0, quant_mode="disparity", K=r.K.float())
    assert (zd - r.depth).abs().max() < 0.02 and (zd - r.depth).abs().max() > 1e-4


def test_structured_light_grazing_holes_and_shadows():
    # floor seen at grazing angles: far rows get holes
    sc = Scene([Plane((0, 1, 0), -0.5)], H=H, W=W)
    r = render(sc)
    zn = structured_light_noise(r.depth, torch.Generator().manual_seed(0), normals=r.normals, points=r.points, grazing_deg=80)
    cosi = -(r.normals * r.points).sum(1, keepdim=True) / r.points.norm(dim=1, keepdim=True)
    graze = r.valid & (cosi < math.cos(math.radians(80)))
    assert graze.any() and (zn[graze] == 0).all() and (zn[r.valid & ~graze] > 0).all()
    # a box in front of a wall casts a shadow on the wall on its left side (projector at +x)
    sc = Scene([Plane((0, 0, -1), 2.0), Box((0.0, 0.0, 1.0), (0.3, 0.3, 0.1))], H=H, W=W)
    r = render(sc)
    zs = structured_light_noise(r.depth, None, sigma_scale=0.0, K=r.K.float(), baseline=0.075)
    sh = r.valid & (zs == 0)
    assert sh.sum() > 10
    assert (r.instance[sh[:, 0]] == 0).all()  # only the wall is shadowed
    cols = sh[0, 0].nonzero()[:, 1]
    box_cols = (r.instance[0] >= 1).nonzero()[:, 1]
    assert cols.max() < box_cols.min() + 1  # left of the box
    # expected width ~ fx b (1/z_box - 1/z_wall)
    fx = float(r.K[0, 0, 0])
    assert abs(sh[0, 0].sum(1).max().item() - fx * 0.075 * (1 / 0.95 - 1 / 2.0)) <= 1.5


def test_tof_flying_pixels_and_amplitude():
    sc = Scene([Plane((0, 0, -1), 3.0), Rect((0, 0, 1.0), (0, 0, -1), (1, 0, 0), (0.4, 0.3), reflectivity=0.5)], H=H, W=W)
    r = render(sc)
    g = torch.Generator().manual_seed(0)
    d, a, m = tof_sensor(r, g, sigma=0.0, flying_prob=1.0, low_amplitude=0.0)
    assert d.shape == a.shape == m.shape == (1, 1, H, W) and m.dtype == torch.bool
    # flying pixels exactly at the depth jump, interpolated between fg and bg
    inst = r.instance[0]
    jump = torch.zeros_like(inst, dtype=torch.bool)
    jump[:, 1:] |= inst[:, 1:] != inst[:, :-1]
    jump[:, :-1] |= inst[:, 1:] != inst[:, :-1]
    jump[1:] |= inst[1:] != inst[:-1]
    jump[:-1] |= inst[1:] != inst[:-1]
    assert torch.equal(m[0, 0], jump)
    assert ((d[m] > 1.0 - 1e-6) & (d[m] < 3.0 + 1e-6)).all() and ((d[m] - r.depth[m]).abs() > 0.1).all()
    assert torch.allclose(d[~m], r.depth[~m], atol=1e-6)
    # amplitude = refl cos / r^2: centre pixel of the rect (refl 0.5, head-on at 1 m)
    cy, cx = H // 2, W // 2
    rr = float(r.points[0, :, cy, cx].norm())
    cos = float(-(r.normals[0, :, cy, cx] * r.points[0, :, cy, cx]).sum() / rr)
    assert float(a[0, 0, cy, cx]) == pytest.approx(0.5 * cos / rr**2, rel=1e-5)
    # noise larger at low amplitude; wrap-around beyond the unambiguous range
    d2, a2, m2 = tof_sensor(r, torch.Generator().manual_seed(1), sigma=0.01, flying=False, low_amplitude=0.0, unambiguous_range=2.5)
    wall = (inst == 0) & ~jump
    assert m2[0, 0][wall].all() and (d2[0, 0][wall] < 2.5).all()
    d3, a3, m3 = tof_sensor(r, torch.Generator().manual_seed(1), sigma=0.01, flying=False, low_amplitude=0.0)
    fg = (inst == 1) & ~jump
    assert (d3 - r.depth)[0, 0][wall].std() > 2 * (d3 - r.depth)[0, 0][fg].std()
    # low-amplitude pixels are random and marked
    d4, a4, m4 = tof_sensor(r, g, low_amplitude=0.2, flying=False)
    assert m4[0, 0][wall].all() and not m4[0, 0][fg].any()
    fr = r.frames(depth=d, amplitude=a)
    assert fr.amplitude is not None


def test_trajectories():
    T, ts = trajectory("random_walk", 90, generator=torch.Generator().manual_seed(0), max_speed=0.1, max_rot=0.1)
    assert T.shape == (90, 4, 4) and T.dtype == torch.float64 and ts.dtype == torch.float64
    assert torch.allclose(ts[1:] - ts[:-1], torch.full((89,), 1 / 30, dtype=torch.float64))
    dtr = (T[1:, :3, 3] - T[:-1, :3, 3]).norm(dim=1) * 30
    dR = T[:-1, :3, :3].transpose(1, 2) @ T[1:, :3, :3]
    ang = torch.arccos(((dR.diagonal(dim1=1, dim2=2).sum(1) - 1) / 2).clamp(-1, 1)) * 30
    assert dtr.max() <= 0.1 + 1e-9 and ang.max() <= 0.1 + 1e-6 and dtr.max() > 0.01
    assert torch.allclose(T[:, :3, :3].transpose(1, 2) @ T[:, :3, :3], torch.eye(3, dtype=torch.float64).expand(90, 3, 3), atol=1e-9)
    T2, _ = trajectory("random_walk", 90, generator=torch.Generator().manual_seed(0))
    assert torch.equal(T, T2)
    T0 = look_at((0, -1, 0), (0, 0, 2))
    S, _ = trajectory("standstill", 10, T0=T0)
    assert torch.equal(S, T0.expand(10, 4, 4))
    P, _ = trajectory("pan_tilt", 60, standstill_frames=(20, 35))
    assert all(torch.equal(P[k], P[20]) for k in range(20, 35)) and not torch.equal(P[35], P[20])
    assert not torch.equal(P[19], P[20])
    # continuity: the motion resumes where it stopped
    Pn, _ = trajectory("pan_tilt", 60)
    assert torch.equal(P[35], Pn[21])
    dR = P[:-1, :3, :3].transpose(1, 2) @ P[1:, :3, :3]
    ang = torch.arccos(((dR.diagonal(dim1=1, dim2=2).sum(1) - 1) / 2).clamp(-1, 1)) * 30
    assert ang.max() <= 2 * math.pi * (0.4 / 12 + 0.15 / 9) + 1e-6
    # the pan turns about the world's gravity axis: no roll for a tilted base pose
    from env3d_torch.data.synthetic import camera_pose

    Pt, _ = trajectory("pan_tilt", 90, T0=camera_pose(1.2, 0.5), pan_amp=0.8, pan_period=3.0)
    assert Pt[:, 1, 0].abs().max() < 1e-12 and torch.allclose(Pt[:, :3, 3], camera_pose(1.2, 0.5)[:3, 3].expand(90, 3))
    O, _ = trajectory("orbit", 30, center=(0, 0.5, 1.5), radius=1.0, height=0.5)
    assert torch.allclose((O[:, :3, 3] - torch.tensor([0, 0.5, 1.5], dtype=torch.float64))[:, [0, 2]].norm(dim=1),
                          torch.ones(30, dtype=torch.float64))
    fwd = O[:, :3, 2]
    to_c = torch.tensor([0, 0.5, 1.5], dtype=torch.float64) - O[:, :3, 3]
    assert torch.allclose(fwd, to_c / to_c.norm(dim=1, keepdim=True))


def test_render_sequence():
    sc = make_preset("kitchen", "far", seed=0, H=H, W=W)
    fr, gt = render_sequence(sc, "pan_tilt", n=5, sensor="structured_light", generator=torch.Generator().manual_seed(0), batch=2)
    assert isinstance(fr, Frames) and fr.depth.shape == (5, 1, H, W) and fr.timestamps.shape == (5,)
    assert gt["T_wc"].shape == (5, 4, 4) and gt["instance"].shape == (5, H, W) and len(gt["instances"]) == 5
    assert torch.equal(gt["T_wc"][0], sc.T_wc)
    fr2, gt2 = render_sequence(sc, "pan_tilt", n=5, sensor="structured_light", generator=torch.Generator().manual_seed(0), batch=5)
    assert torch.equal(fr.depth, fr2.depth) and torch.equal(fr.color, fr2.color)  # independent of the batch split
    ft, gtt = render_sequence(sc, "standstill", n=3, sensor="tof", generator=torch.Generator().manual_seed(0), batch=2)
    ft2, gtt2 = render_sequence(sc, "standstill", n=3, sensor="tof", generator=torch.Generator().manual_seed(0), batch=3)
    assert ft.amplitude is not None and gtt["noise_mask"].shape == (3, 1, H, W)
    assert torch.equal(ft.depth, ft2.depth) and torch.equal(gtt["noise_mask"], gtt2["noise_mask"])
    assert not torch.equal(ft.depth[0], ft.depth[1])  # fresh noise every frame
    fe, _ = render_sequence(sc, "standstill", n=2, sensor=None)
    assert torch.equal(fe.depth[0], fe.depth[1])


def test_empty_and_all_invalid():
    r = render(Scene([], H=8, W=10))
    assert not r.valid.any() and (r.instance == -1).all() and (r.surface_class == -1).all()
    assert r.instances == [{}] and torch.isfinite(r.normals).all() and torch.isfinite(r.points).all()
    # everything behind the camera
    r = render(Scene([Plane((0, 0, 1), 1.0)], H=8, W=10))
    assert not r.valid.any() and r.depth.eq(0).all()
    d, a, m = tof_sensor(r)
    assert d.eq(0).all() and not m.any() and torch.isfinite(a).all()


def test_bad_inputs():
    with pytest.raises(TypeError, match="scene"):
        render("kitchen")
    with pytest.raises(ValueError, match="name"):
        make_preset("garage")
    with pytest.raises(ValueError, match="view"):
        make_preset("table", "medium")
    with pytest.raises(ValueError, match="normal"):
        Plane((0, 0, 0), 1.0)
    with pytest.raises(ValueError, match="radius"):
        Cylinder((0, 0, 1), (0, 1, 0), -0.1, 1.0)
    with pytest.raises(ValueError, match="size"):
        Box((0, 0, 1), (0.1, 0, 0.1))
    with pytest.raises(ValueError, match="u_axis"):
        Rect((0, 0, 1), (0, 0, 1), (0, 0, 2), (1, 1))
    with pytest.raises(TypeError, match="primitives"):
        Scene([1, 2])
    sc = Scene([Plane((0, 0, -1), 2.0)], H=8, W=8)
    with pytest.raises(ValueError, match="T_wc"):
        render(sc, T_wc=torch.eye(3))
    with pytest.raises(ValueError, match="K"):
        render(sc, K=torch.eye(4))
    with pytest.raises(TypeError, match="depth"):
        structured_light_noise(torch.zeros(1, 1, 4, 4, dtype=torch.int64))
    with pytest.raises(ValueError, match="depth"):
        structured_light_noise(torch.zeros(4, 4))
    with pytest.raises(ValueError, match="kind"):
        trajectory("zigzag", 5)
    with pytest.raises(ValueError, match="standstill_frames"):
        trajectory("pan_tilt", 5, standstill_frames=(3, 9))
    with pytest.raises(TypeError, match="unexpected"):
        trajectory("orbit", 5, speed=3)
    with pytest.raises(TypeError, match="rendered"):
        tof_sensor(torch.zeros(1, 1, 4, 4))
    with pytest.raises(ValueError, match="sensor"):
        render_sequence(sc, sensor="lidar")


def test_screen_window_culling_is_exact(monkeypatch):
    import env3d_torch.data.scene as S

    sc = make_preset("table", "near", 3, H=48, W=64)
    T, _ = trajectory("random_walk", 3, generator=torch.Generator().manual_seed(1), T0=sc.T_wc, max_speed=3, max_rot=6)
    a = render(sc, T_wc=T)
    monkeypatch.setattr(S, "_screen_windows", lambda scene, T, K, H, W: [[(0, H, 0, W)] * T.shape[0] for _ in scene.primitives])
    b = render(sc, T_wc=T)
    assert torch.equal(a.depth, b.depth) and torch.equal(a.instance, b.instance) and torch.equal(a.surface_class, b.surface_class)


def test_corner_needs_three_pairwise_creases():
    # a thin panel (2 cm) on a wall, seen obliquely: its side face is a strip between two creases -> EDGE,
    # CORNER only near the panel's top/bottom vertices where three faces meet
    wall = Plane((0, 0, 1), -2.0)
    panel = Box((0.0, 0.0, 1.99), (0.4, 0.4, 0.02))
    sc = Scene([wall, panel], H=120, W=160, T_wc=look_at((0.9, 0.0, 0.6), (0.0, 0.0, 2.0)))
    r = render(sc, band_px=3)
    cls, inst = r.surface_class[0], r.instance[0]
    rows = (inst >= 1).any(1).nonzero()[:, 0]
    mid = slice(int(rows.min()) + 8, int(rows.max()) - 8)
    assert ((cls[mid] == int(SurfaceClass.EDGE)).sum() > 20)
    assert not (cls[mid] == int(SurfaceClass.CORNER)).any()
    assert (cls == int(SurfaceClass.CORNER)).any()


def test_look_at_is_a_proper_camera():
    assert torch.allclose(look_at((0, 0, 0), (0, 0, 1)), torch.eye(4, dtype=torch.float64))
    T = look_at((0.0, -1.0, 0.0), (0.5, 0.0, 2.0))
    R = T[:3, :3]
    assert abs(float(torch.det(R)) - 1) < 1e-12 and float(R[1, 1]) > 0 and abs(float(R[1, 0])) < 1e-12  # y down, no roll


def test_gradcheck_depth_points_normals_wrt_pose():
    from env3d_torch.data.trajectories import so3_exp
    from env3d_torch.data.synthetic import rot_y

    sc = Scene([Plane((0, 0, -1), 2.5), Sphere((0.1, 0.05, 1.5), 0.3), Box((-0.3, 0.2, 1.2), (0.3, 0.3, 0.3), R=rot_y(0.4)),
                Cylinder((0.35, 0.4, 1.4), (0, -1, 0), 0.1, 0.5)], H=6, W=8)
    T0 = look_at((0.02, -0.01, 0.0), (0.0, 0.05, 1.5))

    def f(xi):
        top = torch.cat([so3_exp(xi[:3]) @ T0[:3, :3], (T0[:3, 3] + xi[3:])[:, None]], 1)
        r = render(sc, T_wc=torch.cat([top, T0[3:]], 0), dtype=torch.float64, band_px=0)
        return r.depth, r.points, r.normals

    xi = torch.tensor([1e-3, 2e-3, -1e-3, 0.01, -0.02, 0.005], dtype=torch.float64, requires_grad=True)
    assert len(render(sc, T_wc=T0).instances[0]) >= 4
    assert torch.autograd.gradcheck(f, (xi,), eps=1e-6, atol=1e-5)
    d, _, _ = f(xi)
    d.sum().backward()
    assert torch.isfinite(xi.grad).all() and xi.grad.abs().sum() > 0


def test_presets_have_no_coplanar_touching_planes():
    """Adjacent plane instances of a preset are never coplanar (else no segmenter could separate them)."""
    for name in PRESETS:
        for view in ("near", "far"):
            r = render(make_preset(name, view, seed=0, H=96, W=128), band_px=0)
            inst, pars = r.instance[0], r.instances[0]
            pairs = set()
            for a, b in ((inst[:, 1:], inst[:, :-1]), (inst[1:], inst[:-1])):
                m = (a != b) & (a >= 0) & (b >= 0)
                pairs |= {tuple(sorted(p)) for p in torch.stack([a[m], b[m]], 1).tolist()}
            for i, j in pairs:
                if pars[i]["cls"] != SurfaceClass.PLANE or pars[j]["cls"] != SurfaceClass.PLANE:
                    continue
                ni, nj = pars[i]["params"]["normal"], pars[j]["params"]["normal"]
                same = float(ni @ nj) > math.cos(math.radians(1)) and abs(pars[i]["params"]["d"] - pars[j]["params"]["d"]) < 0.005
                assert not same, (name, view, i, j, pars[i]["kind"], pars[j]["kind"])


def test_gt_segments():
    from env3d_torch import Segment
    from env3d_torch.data.synthetic import gt_segments

    r = render(make_preset("table", "near", 0, H=H, W=W))
    segs = gt_segments(r, 0)
    assert segs and all(isinstance(s, Segment) for s in segs)
    assert {s.id for s in segs} == set(r.instances[0])
    for s in segs:
        assert s.n_pixels == int((r.instance[0] == s.id).sum()) and s.centroid.shape == (3,)
        if s.cls == SurfaceClass.PLANE:
            assert abs(float(s.centroid.double() @ s.params["normal"].double() + s.params["d"])) < 1e-4
        if s.cls == SurfaceClass.CYLINDER:
            assert s.params["height"].shape == (2,) and float(s.params["radius"]) > 0
    with pytest.raises(ValueError, match="b"):
        gt_segments(r, 3)


def _pattern_rendered():
    """A rendered frame whose labels are replaced by a hand-made pattern (20x30): instance 0 is two
    blocks joined by a 2-px neck of EDGE pixels; instance 1 two blocks apart (instance 2 between);
    instance 3 one pixel row (26 px), instance 4 one pixel column (20 px)."""
    import dataclasses

    r = render(make_preset("table", "near", 0, H=20, W=30))
    inst = torch.full((1, 20, 30), -1, dtype=torch.long)
    sc = torch.full((1, 20, 30), int(SurfaceClass.PLANE), dtype=torch.long)
    inst[0, 0:8, 0:10] = 0
    inst[0, 0:8, 12:22] = 0
    inst[0, 3:5, 10:12] = 0  # the neck
    sc[0, 3:5, 10:12] = int(SurfaceClass.EDGE)
    inst[0, 10:20, 0:10] = 1
    inst[0, 10:20, 10:14] = 2
    inst[0, 10:20, 14:24] = 1
    inst[0, 9, 0:26] = 3
    inst[0, 0:20, 28] = 4
    valid = torch.ones(1, 1, 20, 30, dtype=torch.bool)
    return dataclasses.replace(r, instance=inst, surface_class=sc, valid=valid)


def test_gt_regions_visible_and_core():
    from env3d_torch.data.synthetic import gt_regions

    r = _pattern_rendered()
    reg, of = gt_regions(r, 0, s_min=20)
    assert reg.shape == (20, 30) and reg.dtype == torch.int64
    assert sorted(of.values()) == [0, 1, 1, 2]  # instance 0: one patch (joined by the neck)
    assert (reg[3:5, 10:12] == -1).all()  # the crease band is not scored
    assert int((reg == [k for k, g in of.items() if g == 0][0]).sum()) == 160
    reg_c, of_c = gt_regions(r, 0, s_min=20, connect="core")
    assert sorted(of_c.values()) == [0, 0, 1, 1, 2]  # without the band: two pieces
    # the core regions partition the visible ones (same scored pixels)
    assert torch.equal(reg >= 0, reg_c >= 0)
    for k in of_c:
        assert len(torch.unique(reg[reg_c == k])) == 1
    reg_s, of_s = gt_regions(r, 0, s_min=81, connect="core")  # 80-px pieces dropped
    assert sorted(of_s.values()) == [1, 1]
    v = torch.ones(20, 30, dtype=torch.bool)
    v[:, 11] = False  # no depth in the neck's second column: the patches are apart
    assert sorted(gt_regions(r, 0, valid=v, s_min=20)[1].values()) == [0, 0, 1, 1, 2]


def test_gt_regions_min_extent():
    import dataclasses

    from env3d_torch.data.synthetic import gt_regions

    r = _pattern_rendered()
    # one row / one column of pixels fixes no plane: not counted by default, counted with min_extent=1
    assert 3 not in gt_regions(r, 0, s_min=20)[1].values() and 4 not in gt_regions(r, 0, s_min=20)[1].values()
    reg1, of1 = gt_regions(r, 0, s_min=20, min_extent=1)
    assert sorted(of1.values()) == [0, 1, 1, 2, 3, 4]
    assert int((reg1 == [k for k, g in of1.items() if g == 3][0]).sum()) == 26
    inst = r.instance.clone()
    inst[0, 8, 0:26] = 3  # a patch of two rows: counted
    assert 3 in gt_regions(dataclasses.replace(r, instance=inst), 0, s_min=20)[1].values()
    assert 3 not in gt_regions(dataclasses.replace(r, instance=inst), 0, s_min=20, min_extent=3)[1].values()
    sc = r.surface_class.clone()
    sc[0, 8, 0:26] = int(SurfaceClass.EDGE)  # ... also when only one of its rows is scored (the other a band)
    reg, of = gt_regions(dataclasses.replace(r, instance=inst, surface_class=sc), 0, s_min=20)
    assert 3 in of.values() and int((reg == [k for k, g in of.items() if g == 3][0]).sum()) == 26


def test_gt_regions_preset_invariants():
    from env3d_torch.data.synthetic import gt_regions

    r = render(make_preset("cupboard", "near", 0, H=240, W=320))
    reg, of = gt_regions(r, 0, s_min=40)
    reg_c, of_c = gt_regions(r, 0, s_min=40, connect="core")
    inst, sc = r.instance[0], r.surface_class[0]
    for rg, o in ((reg, of), (reg_c, of_c)):
        assert not bool(((sc[rg >= 0] == int(SurfaceClass.EDGE)) | (sc[rg >= 0] == int(SurfaceClass.CORNER))).any())
        for k, g in o.items():
            m = rg == k
            assert int(m.sum()) >= 40 and bool((inst[m] == g).all())
    assert len(of) < len(of_c)  # the side panels' inner faces: one patch each, several pieces without the bands
    for k in of_c:  # every core piece lies in one visible patch (never split, never dropped)
        u = torch.unique(reg[reg_c == k])
        assert len(u) == 1 and int(u) >= 0 and of[int(u)] == of_c[k]


def test_gt_regions_bad_input():
    from env3d_torch.data.synthetic import gt_regions

    r = _pattern_rendered()
    with pytest.raises(TypeError, match="rendered"):
        gt_regions("x")
    with pytest.raises(ValueError, match="b"):
        gt_regions(r, 1)
    with pytest.raises(ValueError, match="connect"):
        gt_regions(r, connect="edges")
    with pytest.raises(ValueError, match="valid"):
        gt_regions(r, valid=torch.ones(3, 3, dtype=torch.bool))
    with pytest.raises(TypeError, match="valid"):
        gt_regions(r, valid=torch.ones(20, 30))
    with pytest.raises(ValueError, match="s_min"):
        gt_regions(r, s_min=0)
    with pytest.raises(ValueError, match="min_extent"):
        gt_regions(r, min_extent=0)
