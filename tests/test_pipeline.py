"""Pipeline (SPEC 3): synthetic sequences through every stage, dynamic point-map update,
batch consistency, upstream gradients, bad input."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from env3d_torch.data import synthetic as syn
from env3d_torch.data.scene import Box, Plane, Scene, default_K, render
from env3d_torch.frames import Frames
from env3d_torch.pipeline import Pipeline
from env3d_torch.types import SurfaceClass

H, W = 96, 128


@pytest.fixture(scope="module")
def kitchen():
    scene = syn.make_preset("kitchen", view="near", seed=0)
    scene.H, scene.W = H, W
    scene.K = syn.default_K(H, W)
    fr, gt = syn.render_sequence(scene, kind="pan_tilt", n=6, sensor=None, generator=torch.Generator().manual_seed(0), batch=6)
    return fr, gt


def _run(fr, gt, bs, **kw):
    p = Pipeline(segmentation={"s_min": 20}, segment_every=2, carve_every=2, initial_pose=gt["T_wc"][0].numpy(), **kw)
    for s in range(0, fr.B, bs):
        p.process(fr[s : s + bs])
    return p


@pytest.fixture(scope="module")
def runs(kitchen):
    fr, gt = kitchen
    return _run(fr, gt, 3), _run(fr, gt, 1)


def test_synthetic_sequence_poses_maps(kitchen, runs):
    fr, gt = kitchen
    p = runs[0]
    P, G = np.stack(p.poses), gt["T_wc"].numpy()
    assert P.shape == (6, 4, 4) and len(p.timestamps) == 6
    assert np.abs(P[:, :3, 3] - G[:, :3, 3]).max() < 0.03  # m, tiny 96x128 images
    # the point map contains the scene: every voxel centroid lies near a rendered surface point
    pm = p.point_map
    assert pm.num_voxels > 1000
    from env3d_torch.camera import unproject

    X = unproject(fr[0:1])[0].reshape(3, -1)
    X = X[:, fr.valid[0].reshape(-1)]
    Xw = (torch.as_tensor(G[0][:3, :3], dtype=torch.float32) @ X + torch.as_tensor(G[0][:3, 3:], dtype=torch.float32)).T
    # the first frame's surfaces are in the map, less what carving under pose error removed. The
    # kitchen's planes lie on whole centimetres (97 % of these points are within 0.05 mm of a voxel
    # face), so a plain lookup measures the sign of sub-millimetre pose errors (ground-truth poses
    # give 0.876); a half-voxel tolerance measures coverage.
    h = 0.5 * pm.voxel
    occ = pm.occupied(Xw)
    for ax in range(3):
        for s in (-h, h):
            occ |= pm.occupied(Xw + torch.eye(3)[ax] * s)
    assert occ.float().mean() > 0.97
    # geometric map: planes (walls, floor, counter) and the kitchen's cylinders (cans)
    classes = {e.cls for e in p.geometric_map.entries}
    assert SurfaceClass.PLANE in classes
    assert len(p.geometric_map) >= 3
    tt = p.timing_table()
    assert {"filters", "registration", "point_map", "segmentation", "map", "total"} <= set(tt)
    assert tt["total"] >= tt["point_map"] >= tt["point_map.carve"] >= 0


def test_batch_equals_frame_by_frame(runs):
    a, b = runs
    np.testing.assert_allclose(np.stack(a.poses), np.stack(b.poses), atol=1e-5)
    na, nb = a.point_map.num_voxels, b.point_map.num_voxels
    assert abs(na - nb) <= 0.002 * na  # identical up to voxel-boundary rounding of float poses
    common = np.intersect1d(a.point_map.keys.numpy(), b.point_map.keys.numpy())
    assert len(common) >= 0.998 * na
    assert [e.cls for e in a.geometric_map.entries] == [e.cls for e in b.geometric_map.entries]


def test_overlap_gives_the_same_results(kitchen, runs):
    """Segmentation on the worker thread (default) = segmentation inline: same poses, point map,
    label images and geometric map."""
    fr, gt = kitchen
    a = runs[0]
    assert a.overlap
    b = _run(fr, gt, 3, overlap=False)
    np.testing.assert_array_equal(np.stack(a.poses), np.stack(b.poses))
    np.testing.assert_array_equal(a.point_map.keys.numpy(), b.point_map.keys.numpy())
    assert [(e.cls, e.n_fused if hasattr(e, "n_fused") else None) for e in a.geometric_map.entries] == [
        (e.cls, e.n_fused if hasattr(e, "n_fused") else None) for e in b.geometric_map.entries
    ]
    oa = a.process(fr[0:2])
    ob = b.process(fr[0:2])
    assert oa[0].segmentation is not None and ob[0].segmentation is not None
    assert torch.equal(oa[0].segmentation.labels, ob[0].segmentation.labels)
    a.close()
    assert a._worker is None


def test_overlap_worker_errors_propagate(kitchen):
    fr, _ = kitchen
    p = Pipeline(segmentation={"no_such_threshold": 1.0}, segment_every=1)
    with pytest.raises(TypeError):
        p.process(fr[0:2])
    with pytest.raises(TypeError, match="overlap"):
        Pipeline(overlap=1)


def _box_scene(with_box: bool) -> Scene:
    prims = [Plane((0.0, 0.0, -1.0), 2.0)]  # wall at z = 2 m facing the camera
    if with_box:
        prims.append(Box((0.0, 0.0, 1.2), (0.3, 0.3, 0.3)))
    return Scene(prims, K=default_K(48, 64), H=48, W=64)


def test_removed_object_is_carved():
    T0 = torch.eye(4, dtype=torch.float64)
    def frames(with_box):
        r = render(_box_scene(with_box), T_wc=T0[None].expand(3, 4, 4).contiguous(), H=48, W=64)
        return Frames.from_depth(r.depth, r.K.float())
    p = Pipeline(stages=["point_map"], carve_every=1, map={"point_map": {"stride": 1, "carve_window": 1}})
    p.process(frames(True))
    z = p.point_map.points()[:, 2]
    n_box = int((z < 1.5).sum())
    n_wall = int((z > 1.9).sum())
    assert n_box > 50 and n_wall > 500  # box front face (z = 1.05 m) and the wall around it
    p.process(frames(False))
    z = p.point_map.points()[:, 2]
    assert int((z < 1.5).sum()) == 0  # every voxel of the removed box was carved
    assert int((z > 1.9).sum()) > n_wall  # the wall stays and the part behind the box is added


def test_upstream_gets_gradients(kitchen):
    fr, gt = kitchen

    from _modules import DepthScale

    up = DepthScale()
    n_before = torch.get_num_threads()
    p = Pipeline(stages=["filters", "registration", "point_map"], upstream=up, num_threads=1)
    p.process(fr[0:2])
    assert torch.get_num_threads() == n_before  # restored after process()
    p.last_frames.depth.sum().backward()
    assert up.s.grad is not None and torch.isfinite(up.s.grad) and up.s.grad.abs() > 0
    # without grad mode the pipeline keeps nothing
    with torch.no_grad():
        p.process(fr[2:3])
    assert not p.last_frames.depth.requires_grad


def test_empty_frames_give_empty_maps():
    fr = Frames.from_depth(torch.zeros(3, 1, 32, 40), default_K(32, 40))
    p = Pipeline(segmentation={"s_min": 20})
    outs = p.process(fr)
    assert len(outs) == 3 and all(np.isfinite(o.T_wc).all() for o in outs)
    assert p.point_map.num_voxels == 0 and len(p.geometric_map) == 0
    assert all(np.isfinite(v) for v in p.timing_table().values())


def test_bad_input():
    with pytest.raises(ValueError, match="stages"):
        Pipeline(stages=["nope"])
    with pytest.raises(ValueError, match="segment_every"):
        Pipeline(segment_every=0)
    with pytest.raises(ValueError, match="carve_every"):
        Pipeline(carve_every=-1)
    with pytest.raises(ValueError, match="num_threads"):
        Pipeline(num_threads=-1)
    with pytest.raises(TypeError, match="frames"):
        Pipeline(stages=["point_map"]).process(torch.zeros(1, 1, 8, 8))
