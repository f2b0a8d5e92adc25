"""Point map: voxel integration, occupancy, carving (A4), deltas, export, bad input."""
import inspect
import pathlib

import numpy as np
import pytest
import torch

from env3d_torch import Frames
from env3d_torch.maps import PointMap, pack_keys, unpack_keys, voxelize

F64 = torch.float64


def K_small(W=40, H=30, f=40.0):
    return torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], dtype=torch.float32)


def pose(t=(0.0, 0.0, 0.0), yaw=0.0):
    T = torch.eye(4, dtype=F64)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:3, :3] = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=F64)
    T[:3, 3] = torch.tensor(t, dtype=F64)
    return T


def test_pack_unpack_roundtrip():
    idx = torch.tensor([[0, 0, 0], [-1, 2, -3], [2**20 - 1, -(2**20), 5]])
    assert torch.equal(unpack_keys(pack_keys(idx)), idx)
    with pytest.raises(ValueError, match="idx"):
        pack_keys(torch.tensor([[2**20, 0, 0]]))


def test_occupied_exact_on_known_voxels():
    g = torch.Generator().manual_seed(0)
    idx = torch.unique(torch.randint(-20, 20, (300, 3), generator=g), dim=0)
    v = 0.01
    pm = PointMap(voxel=v)
    # several points per voxel, anywhere inside it
    pts = ((idx[:, None, :].double() + torch.rand(idx.shape[0], 4, 3, generator=g, dtype=F64) * 0.98 + 0.01) * v).reshape(-1, 3)
    pm.integrate(pts)
    assert pm.num_voxels == idx.shape[0]
    grid = torch.stack(torch.meshgrid(*[torch.arange(-21, 21)] * 3, indexing="ij"), -1).reshape(-1, 3)
    q = (grid.double() + 0.5) * v
    truth = (grid[:, None, :] == idx[None]).all(-1).any(1)
    assert torch.equal(pm.occupied(q), truth)
    # points just inside the voxel faces
    eps = 1e-6
    lo = idx.double() * v + eps
    hi = (idx.double() + 1) * v - eps
    assert pm.occupied(lo).all() and pm.occupied(hi).all()
    assert not pm.occupied(torch.tensor([[float("nan"), 0, 0]], dtype=F64)).any()


def test_centroid_and_colour_are_running_means():
    pm = PointMap(voxel=0.1)
    a = torch.tensor([[0.01, 0.02, 0.03], [0.05, 0.06, 0.07]], dtype=F64)
    pm.integrate(a, colors=torch.tensor([[1.0, 0, 0], [0, 0, 1.0]], dtype=F64))
    pm.integrate(torch.tensor([[0.09, 0.01, 0.02]], dtype=F64), colors=torch.tensor([[0, 1.0, 0]], dtype=F64))
    assert pm.num_voxels == 1
    want = torch.tensor([0.15, 0.09, 0.12], dtype=F64) / 3
    assert torch.allclose(pm.points()[0].double(), want, atol=1e-7)
    assert torch.allclose(pm.colors()[0].double(), torch.full((3,), 1 / 3, dtype=F64), atol=1e-6)
    assert int(pm.counts()[0]) == 3
    assert pm.points().dtype == torch.float32


def wall_depth(H=30, W=40, z=2.0, box=None):
    d = torch.full((1, 1, H, W), z)
    if box is not None:
        (r0, r1, c0, c1, zb) = box
        d[..., r0:r1, c0:c1] = zb
    return d


def test_integrate_frames_with_pose_and_batch_consistency():
    K = K_small()
    d1 = wall_depth()
    d2 = wall_depth(z=1.5, box=(5, 15, 10, 20, 1.0))
    T1, T2 = pose((0.1, 0.0, 0.0)), pose((0.0, 0.2, 0.3), yaw=0.3)
    fr = Frames.from_depth(torch.cat([d1, d2]), K)
    a = PointMap(voxel=0.02)
    a.integrate(fr, torch.stack([T1, T2]))
    b = PointMap(voxel=0.02)
    b.integrate(Frames.from_depth(d1, K), T1)
    b.integrate(Frames.from_depth(d2, K), T2)
    assert torch.equal(a.keys, b.keys)
    assert torch.equal(a.counts(), b.counts())
    assert torch.allclose(a.points(), b.points(), atol=1e-6)
    # frame 1: wall at z = 2 in camera frame, shifted by x = 0.1 in the world
    c = PointMap(voxel=0.02)
    c.integrate(Frames.from_depth(d1, K), T1)
    P = c.points().double()
    assert torch.allclose(P[:, 2], torch.full_like(P[:, 2], 2.0), atol=1e-6)
    assert c.counts().sum() == 30 * 40


def test_stride_subsamples_pixels():
    K = K_small()
    fr = Frames.from_depth(wall_depth(), K, color=torch.rand(1, 3, 30, 40))
    a = PointMap(voxel=0.001, stride=2)
    a.integrate(fr, torch.eye(4, dtype=F64))
    assert int(a.counts().sum()) == 15 * 20
    with pytest.raises(ValueError, match="stride"):
        PointMap(stride=0)


def test_empty_and_invalid_frames():
    K = K_small()
    pm = PointMap()
    pm.integrate(Frames.from_depth(torch.zeros(1, 1, 30, 40), K), torch.eye(4, dtype=F64))
    assert pm.num_voxels == 0
    assert pm.points().shape == (0, 3) and pm.colors() is None
    assert pm.occupied(torch.zeros(5, 3)).sum() == 0
    assert pm.carve(torch.zeros(30, 40), K, torch.eye(4, dtype=F64)) == 0
    added, removed = pm.delta_since(0)
    assert added.numel() == 0 and removed.numel() == 0
    pm.integrate(torch.zeros(0, 3))
    assert pm.num_voxels == 0
    # far points are cut by max_range
    pm2 = PointMap(max_range=1.0)
    pm2.integrate(Frames.from_depth(wall_depth(), K), torch.eye(4, dtype=F64))
    assert pm2.num_voxels == 0


def test_carving_removes_a_removed_object():
    K = K_small()
    T = torch.eye(4, dtype=F64)
    with_box = wall_depth(box=(8, 20, 12, 28, 1.0))
    pm = PointMap(voxel=0.02, miss_limit=2)
    pm.integrate(Frames.from_depth(with_box, K), T)
    box_pts = pm.points()[pm.points()[:, 2] < 1.5].clone()
    wall_pts = pm.points()[pm.points()[:, 2] > 1.5].clone()
    n_before = pm.num_voxels
    assert box_pts.shape[0] > 0
    # the object is gone: the wall is seen through where it was; view from a shifted pose too
    empty = wall_depth()
    T2 = pose((0.05, 0.0, 0.0))
    assert pm.carve(empty[0, 0], K, T) == 0  # one miss only
    removed = pm.carve(Frames.from_depth(empty, K).depth, K[None], T2)
    assert removed > 0
    assert not pm.occupied(box_pts).any()
    # the wall stays (wall voxels hidden behind the box earlier were never integrated)
    assert pm.occupied(wall_pts).float().mean() > 0.95
    assert pm.num_voxels < n_before
    _, rem = pm.delta_since(1)
    assert rem.numel() == removed


def test_carving_keeps_occluded_and_out_of_view_voxels():
    K = K_small()
    T = torch.eye(4, dtype=F64)
    pm = PointMap(voxel=0.02, miss_limit=1)
    pm.integrate(torch.tensor([[0.0, 0.0, 3.0], [5.0, 0.0, 1.0], [0.0, 0.0, -1.0]], dtype=F64))
    # wall at 2 m: the voxel at 3 m is behind it (occluded), the others are out of view
    assert pm.carve(wall_depth()[0], K, T) == 0
    assert pm.num_voxels == 3
    # a voxel on the measured surface survives
    pm.integrate(torch.tensor([[0.0, 0.0, 2.0]], dtype=F64))
    assert pm.carve(wall_depth()[0, 0], K, T) == 0
    # a voxel 4 cm in front of the wall: kept with the default margin, carved with a tighter one
    pm.integrate(torch.tensor([[0.0125, 0.0125, 1.96]], dtype=F64))
    assert pm.carve(wall_depth()[0, 0], K, T) == 0
    assert pm.carve(wall_depth()[0, 0], K, T, margin=0.02) == 1
    with pytest.raises(ValueError, match="margin"):
        pm.carve(wall_depth()[0, 0], K, T, margin=-1.0)


def test_float64_points():
    pm = PointMap(voxel=0.05, dtype="float64")
    pm.integrate(torch.rand(50, 3, dtype=F64))
    assert pm.points().dtype == torch.float64


def test_delta_roundtrip_on_operator_side():
    K = K_small()
    robot = PointMap(voxel=0.02, miss_limit=1)
    op = PointMap(voxel=0.02)
    robot.integrate(Frames.from_depth(wall_depth(box=(8, 20, 12, 28, 1.0)), K), torch.eye(4, dtype=F64))
    a, r = robot.delta_since(0)
    op.apply_delta(a, r)
    v = robot.version
    robot.carve(wall_depth()[0, 0], K, torch.eye(4, dtype=F64))
    robot.integrate(Frames.from_depth(wall_depth(), K), torch.eye(4, dtype=F64))
    a, r = robot.delta_since(v)
    assert r.numel() > 0
    op.apply_delta(a, r)
    assert torch.equal(op.keys, robot.keys)
    # voxel centres agree with the robot's centroids to half a voxel
    assert (op.points() - robot.points()).abs().max() <= 0.01 + 1e-6


def test_voxelize_gradcheck_and_values():
    g = torch.Generator().manual_seed(1)
    p = torch.rand(12, 3, generator=g, dtype=F64).mul(0.05).requires_grad_()
    keys, cent, cnt, _ = voxelize(p, 0.02)
    assert cnt.sum() == 12 and keys.shape[0] == cent.shape[0]
    torch.autograd.gradcheck(lambda x: voxelize(x, 0.02)[1], (p,))


def test_export_ply(tmp_path: pathlib.Path):
    import open3d as o3d

    pm = PointMap(voxel=0.05)
    pm.integrate(torch.rand(500, 3, dtype=F64), colors=torch.rand(500, 3, dtype=F64))
    path = pm.export_ply(tmp_path / "pk.ply")
    pc = o3d.io.read_point_cloud(str(path))
    assert len(pc.points) == pm.num_voxels and pc.has_colors()


def test_bad_input():
    with pytest.raises(ValueError, match="voxel"):
        PointMap(voxel=0)
    with pytest.raises(ValueError, match="carve_window"):
        PointMap(carve_window=2)
    pm = PointMap()
    with pytest.raises(ValueError, match="points"):
        pm.integrate(torch.zeros(4, 2))
    with pytest.raises(TypeError, match="points"):
        pm.integrate(torch.zeros(4, 3, dtype=torch.int64))
    with pytest.raises(TypeError, match="T_wc"):
        pm.integrate(Frames.from_depth(torch.ones(1, 1, 4, 4), K_small(4, 4)))
    with pytest.raises(TypeError, match="T_wc"):
        pm.integrate(torch.zeros(4, 3), T_wc=torch.eye(4))
    with pytest.raises(ValueError, match="T_wc"):
        pm.integrate(Frames.from_depth(torch.ones(2, 1, 4, 4), K_small(4, 4)), torch.eye(4, dtype=F64)[None].repeat(3, 1, 1))
    with pytest.raises(ValueError, match="colors"):
        pm.integrate(torch.zeros(4, 3), colors=torch.zeros(3, 3))
    with pytest.raises(ValueError, match="depth"):
        pm.carve(torch.ones(2, 3, 4, 4), K_small(4, 4), torch.eye(4, dtype=F64))
    with pytest.raises(ValueError, match="K"):
        pm.carve(torch.ones(4, 4), torch.eye(2), torch.eye(4, dtype=F64))
    with pytest.raises(ValueError, match="points"):
        pm.occupied(torch.zeros(3))


def test_config_keys_match_signatures():
    import yaml

    from env3d_torch.maps import GeometricMap

    cfg = yaml.safe_load(pathlib.Path(__file__).resolve().parents[1].joinpath("configs/map/default.yaml").read_text())
    for key, cls in (("point_map", PointMap), ("geometric_map", GeometricMap)):
        params = [p for p in inspect.signature(cls.__init__).parameters if p != "self"]
        assert list(cfg[key]) == params
        obj = cls(**cfg[key])
        for k, v in cfg[key].items():
            if k in ("device", "dtype", "id_start"):
                continue
            assert getattr(obj, k) == v


def test_hybrid_map_update_and_save(tmp_path: pathlib.Path):
    import json

    import yaml

    from env3d_torch import Segment, SurfaceClass
    from env3d_torch.maps import HybridMap

    cfg = yaml.safe_load(pathlib.Path(__file__).resolve().parents[1].joinpath("configs/map/default.yaml").read_text())
    hm = HybridMap(**cfg)
    K = K_small()
    hull = torch.tensor([[-0.5, -0.4, 2.0], [0.5, -0.4, 2.0], [0.5, 0.4, 2.0], [-0.5, 0.4, 2.0]])
    seg = Segment(id=0, cls=SurfaceClass.PLANE, n_pixels=1200, centroid=torch.tensor([0, 0, 2.0]),
                  params={"normal": torch.tensor([0, 0, -1.0]), "d": torch.tensor(2.0)}, hull=hull)
    ids = hm.update(Frames.from_depth(wall_depth(box=(8, 20, 12, 28, 1.0)), K), torch.eye(4, dtype=F64), [seg], 0.0)
    assert ids == [1] and hm.pk.num_voxels > 0
    for _ in range(2):
        hm.update(Frames.from_depth(wall_depth(), K), torch.eye(4, dtype=F64), [seg], 1.0)
    assert len(hm.gk) == 1 and hm.gk.get(1).n_fusions == 3
    box = torch.tensor([[0.0125, 0.0125, 1.0], [0.0375, -0.0125, 1.0]], dtype=F64)  # pixel centres on the box
    assert not hm.pk.occupied(box).any()  # the box was carved
    paths = hm.save(tmp_path)
    assert json.loads(paths["geometric_map"].read_text())["entries"][0]["id"] == 1
    assert all(pathlib.Path(p).stat().st_size > 0 for p in paths.values())
    with pytest.raises(ValueError, match="frames"):
        hm.update(Frames.from_depth(torch.ones(2, 1, 4, 4), K_small(4, 4)), torch.eye(4, dtype=F64))


def test_carve_subsample_round_robin_reaches_every_voxel():
    K = K_small()
    T = torch.eye(4, dtype=F64)
    full = PointMap(voxel=0.02, miss_limit=1)
    sub = PointMap(voxel=0.02, miss_limit=1, carve_subsample=3)
    for pm in (full, sub):
        pm.integrate(Frames.from_depth(wall_depth(box=(8, 20, 12, 28, 1.0)), K), T)
    n_box = int((full.points()[:, 2] < 1.5).sum())
    assert full.carve(wall_depth()[0, 0], K, T) == n_box
    got = [sub.carve(wall_depth()[0, 0], K, T) for _ in range(3)]
    assert all(0 < g < n_box for g in got) and sum(got) == n_box  # a third per call, all after 3
    assert torch.equal(full.keys, sub.keys)
    with pytest.raises(ValueError, match="carve_subsample"):
        PointMap(carve_subsample=0)


def test_batched_frames_equal_one_by_one_float32_fast_path():
    K = K_small()
    d = [wall_depth(z=2.0 + 0.1 * k) for k in range(3)]
    Ts = torch.stack([pose((0.03 * k, 0.0, 0.0)) for k in range(3)])
    a, b = PointMap(voxel=0.02, stride=2), PointMap(voxel=0.02, stride=2)
    a.integrate(Frames.from_depth(torch.cat(d), K), Ts)
    for k in range(3):
        b.integrate(Frames.from_depth(d[k], K), Ts[k])
    assert torch.equal(a.keys, b.keys) and torch.equal(a.counts(), b.counts())
    torch.testing.assert_close(a.points(), b.points())
    assert a.counts().sum() == 3 * 15 * 20  # every 2nd row / column of 30 x 40
