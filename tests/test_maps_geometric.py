"""Geometric map: plane / cylinder fusion (6.60–6.68), edits, queries, export, bad input."""
import math
import pathlib

import numpy as np
import pytest
import torch

from env3d_torch import Segment, SurfaceClass
from env3d_torch.maps import GeometricMap, MapEntry, Polygon3D, fuse_cylinders, fuse_planes
from env3d_torch.maps.export import triangulate_polygon

F64 = torch.float64
I4 = torch.eye(4, dtype=F64)


def rot(axis, ang):
    a = torch.tensor(axis, dtype=F64)
    a = a / a.norm()
    Kx = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=F64)
    return torch.eye(3, dtype=F64) + math.sin(ang) * Kx + (1 - math.cos(ang)) * Kx @ Kx


def pose(R=None, t=(0, 0, 0)):
    T = torch.eye(4, dtype=F64)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = torch.tensor(t, dtype=F64)
    return T


def to_cam(T_wc, P):
    R, t = T_wc[:3, :3], T_wc[:3, 3]
    return (P - t) @ R


def plane_seg(T_wc, n_w, d_w, hull_w, holes_w=(), color=None, sid=0):
    """A plane segment in the camera frame of ``T_wc`` from world geometry."""
    R, t = T_wc[:3, :3], T_wc[:3, 3]
    n_w = torch.as_tensor(n_w, dtype=F64)
    n_c = R.T @ n_w
    d_c = float(d_w) + float(n_w @ t)
    return Segment(id=sid, cls=SurfaceClass.PLANE, n_pixels=100, centroid=None,
                   params={"normal": n_c.float(), "d": torch.tensor(d_c)}, hull=to_cam(T_wc, hull_w).float(),
                   holes=[to_cam(T_wc, h).float() for h in holes_w],
                   color=None if color is None else torch.tensor(color))


def rect_xy(x0, x1, y0, y1, z=2.0):
    return torch.tensor([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], dtype=F64)


N_WALL = (0.0, 0.0, -1.0)  # wall z = 2 facing the origin: -z + 2 = 0


def test_two_overlapping_views_give_one_entry_covering_both():
    gm = GeometricMap()
    Ta = pose(rot((0, 1, 0), 0.2), (0.1, 0.0, 0.0))
    Tb = pose(rot((1, 0, 0), -0.15), (0.6, 0.1, 0.2))
    A = rect_xy(0, 1, 0, 1)
    B = rect_xy(0.5, 1.5, 0.2, 1.2)
    ia = gm.insert([plane_seg(Ta, N_WALL, 2.0, A, color=(1, 0, 0))], Ta, 0.0)
    ib = gm.insert([plane_seg(Tb, N_WALL, 2.0, B, color=(0, 0, 1))], Tb, 1.0)
    assert ia == ib and len(gm) == 1
    e = gm.get(ia[0])
    assert e.area == pytest.approx(1.0 + 1.0 - 0.5 * 0.8, rel=1e-3)
    assert e.n_fusions == 2 and e.first_seen == 0.0 and e.last_seen == 1.0
    assert torch.allclose(e.params["normal"], torch.tensor(N_WALL, dtype=F64), atol=1e-6)
    assert float(e.params["d"]) == pytest.approx(2.0, abs=1e-6)
    assert torch.allclose(e.color, torch.tensor([0.5, 0.0, 0.5], dtype=F64), atol=1e-6)
    # every input corner lies on or inside the fused hull
    for P in (A, B):
        for p in P:
            assert gm.distance(e.id, p) < 1e-3
    assert len(e.hull) == 1 and e.hull[0].outer[:, 2].sub(2.0).abs().max() < 1e-6


def test_non_candidates_stay_separate():
    gm = GeometricMap()
    gm.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(0, 1, 0, 1))], I4)
    gm.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(2, 3, 0, 1))], I4)  # same plane, far away
    gm.insert([plane_seg(I4, N_WALL, 2.2, rect_xy(0, 1, 0, 1, z=2.2))], I4)  # parallel, 20 cm behind
    R = rot((0, 1, 0), 0.4)
    n = R @ torch.tensor(N_WALL, dtype=F64)
    P = rect_xy(0, 1, 0, 1) - torch.tensor([0.5, 0.5, 2.0], dtype=F64)
    P = P @ R.T + torch.tensor([0.5, 0.5, 2.0], dtype=F64)
    gm.insert([plane_seg(I4, n, -float(n @ torch.tensor([0.5, 0.5, 2.0], dtype=F64)), P)], I4)  # tilted 0.4 rad
    assert len(gm) == 4


def test_touching_views_within_margin_merge():
    gm = GeometricMap(margin=0.02)
    gm.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(0, 1, 0, 1))], I4)
    gm.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(1.01, 2, 0, 1))], I4)
    assert len(gm) == 1
    assert gm.entries[0].area == pytest.approx(2.0 - 0.01 + 0.01, rel=2e-2)
    gm2 = GeometricMap(margin=0.0)
    gm2.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(0, 1, 0, 1))], I4)
    gm2.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(1.01, 2, 0, 1))], I4)
    assert len(gm2) == 2


def test_concave_polygon_with_hole_union():
    gm = GeometricMap()
    L = torch.tensor([[0, 0, 2], [2, 0, 2], [2, 1, 2], [1, 1, 2], [1, 2, 2], [0, 2, 2]], dtype=F64)  # L, area 3
    hole = rect_xy(0.2, 0.6, 0.2, 0.6)
    gm.insert([plane_seg(I4, N_WALL, 2.0, L, holes_w=[hole])], I4)
    e = gm.entries[0]
    assert e.area == pytest.approx(3.0 - 0.16, rel=1e-3)
    assert len(e.hull[0].holes) == 1
    # fill the notch of the L: union is the 2x2 square minus the hole
    gm.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(0.9, 2, 0.9, 2))], I4)
    assert len(gm) == 1 and gm.entries[0].area == pytest.approx(4.0 - 0.16, rel=1e-3)
    # a view covering the hole closes it
    gm.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(0.1, 0.7, 0.1, 0.7))], I4)
    assert gm.entries[0].area == pytest.approx(4.0, rel=1e-3)
    assert gm.entries[0].hull[0].holes == []


def test_new_segment_bridging_two_entries_merges_them():
    gm = GeometricMap()
    gm.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(0, 1, 0, 1))], I4)
    gm.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(2, 3, 0, 1))], I4)
    v = gm.version
    assert len(gm) == 2
    gm.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(0.5, 2.5, 0.2, 0.8))], I4)
    assert len(gm) == 1
    assert gm.entries[0].area == pytest.approx(2.0 + 1.0 * 0.6, rel=1e-3)
    added, changed, removed = gm.changes_since(v)
    assert [e.id for e in changed] == [1] and removed == [2] and added == []


def test_batch_equals_one_by_one():
    segs = [plane_seg(I4, N_WALL, 2.0, rect_xy(0, 1, 0, 1)), plane_seg(I4, N_WALL, 2.0, rect_xy(0.5, 1.5, 0, 1)),
            plane_seg(I4, N_WALL, 2.0, rect_xy(3, 4, 0, 1))]
    a = GeometricMap()
    a.insert(segs, I4)
    b = GeometricMap()
    for s in segs:
        b.insert([s], I4)
    assert [e.id for e in a.entries] == [e.id for e in b.entries]
    for ea, eb in zip(a.entries, b.entries):
        assert ea.area == pytest.approx(eb.area)
        assert torch.allclose(ea.params["normal"], eb.params["normal"])


def test_low_pass_fusion_of_noisy_planes():
    g = torch.Generator().manual_seed(0)
    gm = GeometricMap()
    n_true = torch.tensor(N_WALL, dtype=F64)
    single_n, single_d = [], []
    for k in range(40):
        n = n_true + 0.01 * torch.randn(3, generator=g, dtype=F64)
        n = n / n.norm()
        d = 2.0 + 0.01 * float(torch.randn(1, generator=g, dtype=F64))
        c = torch.tensor([0.5, 0.5, 0.0], dtype=F64)
        c[2] = (-d - n[0] * c[0] - n[1] * c[1]) / n[2]
        u = torch.linalg.cross(n, torch.tensor([0, 1.0, 0], dtype=F64))
        u = u / u.norm()
        v = torch.linalg.cross(n, u)
        P = torch.stack([c + 0.5 * (a * u + b * v) for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
        gm.insert([plane_seg(I4, n, d, P)], I4)
        single_n.append(math.acos(min(1.0, float(n @ n_true))))
        single_d.append(abs(d - 2.0))
    assert len(gm) == 1
    e = gm.entries[0]
    err_n = math.acos(min(1.0, float(e.params["normal"] @ n_true)))
    err_d = abs(float(e.params["d"]) - 2.0)
    assert err_n < 0.5 * np.mean(single_n) and err_n < 0.01
    assert err_d < 0.5 * np.mean(single_d) and err_d < 0.003


# ----------------------------------------------------------------------------- cylinders
def cyl_hull(o, r, b0, b1, h0, h1, n=12):
    """Hull of the patch of the cylinder (axis y through o) between angles b0..b1 and heights h0..h1."""
    b = torch.linspace(b0, b1, n, dtype=F64)
    o = torch.as_tensor(o, dtype=F64)
    def ring(bb, h):
        return torch.stack([o[0] + r * torch.cos(bb), torch.full_like(bb, o[1] + h), o[2] + r * torch.sin(bb)], 1)
    return torch.cat([ring(b, h0), ring(b.flip(0), h1)])


def cyl_seg(T_wc, o, r, hull_w, axis=(0.0, 1.0, 0.0), sid=0, color=None):
    R, t = T_wc[:3, :3], T_wc[:3, 3]
    a_c = R.T @ torch.tensor(axis, dtype=F64)
    o_c = R.T @ (torch.as_tensor(o, dtype=F64) - t)
    return Segment(id=sid, cls=SurfaceClass.CYLINDER, n_pixels=100, centroid=None,
                   params={"axis": a_c, "origin": o_c, "radius": torch.tensor(r, dtype=F64), "height": torch.tensor([0.0, 1.0])},
                   hull=to_cam(T_wc, hull_w), color=None if color is None else torch.tensor(color))


def test_cylinder_seen_from_two_sides_becomes_one_entry():
    o, r = (0.3, 0.0, 3.0), 0.15
    gm = GeometricMap()
    # front view (camera at origin looks along +z: sees angles around -pi/2), then from the side
    Tf = I4
    Ts = pose(rot((0, 1, 0), -math.pi / 2), (2.0, 0.0, 3.0))
    h1 = cyl_hull(o, r, -math.pi / 2 - 1.2, -math.pi / 2 + 1.2, 0.0, 0.8)
    h2 = cyl_hull(o, r, -0.9, 0.9, 0.1, 0.9)
    i1 = gm.insert([cyl_seg(Tf, o, r, h1)], Tf)
    i2 = gm.insert([cyl_seg(Ts, o, r, h2)], Ts)
    assert i1 == i2 and len(gm) == 1
    e = gm.get(i1[0])
    assert e.cls == SurfaceClass.CYLINDER
    # union area in the unrolled plane: 2.4 r x 0.8 + 1.8 r x 0.8 - overlap (0.6 r x 0.7)
    want = r * (2.4 * 0.8 + 1.8 * 0.8 - (-math.pi / 2 + 1.2 + 0.9) * 0.7)
    assert e.area == pytest.approx(want, rel=0.02)
    assert float(e.params["radius"]) == pytest.approx(r, abs=1e-9)
    ax = e.params["axis"]
    assert abs(abs(float(ax[1])) - 1.0) < 1e-9
    perp = (e.params["origin"] - torch.tensor(o, dtype=F64))
    perp = perp - (perp @ ax) * ax
    assert perp.norm() < 1e-9
    lo, hi = e.params["height"].tolist()
    assert hi - lo == pytest.approx(0.9, abs=1e-6)
    # all hull points lie on the cylinder
    P = torch.cat([p.outer for p in e.hull])
    rad = ((P[:, [0, 2]] - torch.tensor([o[0], o[2]], dtype=F64)).norm(dim=1))
    assert (rad - r).abs().max() < 1e-9


def test_cylinder_all_around_closes_across_the_seam():
    o, r = (0.0, 0.0, 3.0), 0.2
    gm = GeometricMap()
    for k in range(8):
        b0 = k * 1.0
        gm.insert([cyl_seg(I4, o, r, cyl_hull(o, r, b0, b0 + 1.6, 0.0, 1.0))], I4)
    assert len(gm) == 1
    e = gm.entries[0]
    assert e.area == pytest.approx(2 * math.pi * r * 1.0, rel=0.01)
    assert e.n_fusions == 8


def test_parallel_cylinders_side_by_side_stay_separate():
    gm = GeometricMap()
    r = 0.04
    for x in (0.0, 0.12):
        o = (x, 0.0, 1.0)
        gm.insert([cyl_seg(I4, o, r, cyl_hull(o, r, -math.pi / 2 - 1, -math.pi / 2 + 1, 0, 0.15))], I4)
    assert len(gm) == 2


def test_fusion_functions_gradcheck():
    g = torch.Generator().manual_seed(0)
    n = torch.randn(3, 3, generator=g, dtype=F64) * 0.05 + torch.tensor([0, 0, -1.0], dtype=F64)
    n = (n / n.norm(dim=1, keepdim=True)).requires_grad_()
    d = torch.rand(3, generator=g, dtype=F64).requires_grad_()
    w = torch.rand(3, generator=g, dtype=F64).add(0.5).requires_grad_()
    torch.autograd.gradcheck(lambda a, b, c: torch.cat([fuse_planes(a, b, c)[0], fuse_planes(a, b, c)[1][None]]), (n, d, w))
    o = torch.randn(3, 3, generator=g, dtype=F64).requires_grad_()
    r = torch.rand(3, generator=g, dtype=F64).requires_grad_()
    torch.autograd.gradcheck(lambda a, oo, rr, ww: torch.cat([x.reshape(-1) for x in fuse_cylinders(a, oo, rr, ww)]), (n, o, r, w))


# ----------------------------------------------------------------------------- edits and queries
def make_room():
    gm = GeometricMap()
    floor = torch.tensor([[-1, 0, 0], [1, 0, 0], [1, 0, 2], [-1, 0, 2]], dtype=F64)  # y = 0, normal up (-y)
    table = torch.tensor([[-0.3, -0.75, 0.8], [0.3, -0.75, 0.8], [0.3, -0.75, 1.4], [-0.3, -0.75, 1.4]], dtype=F64)
    gm.insert([plane_seg(I4, (0, -1.0, 0), 0.0, floor), plane_seg(I4, (0, -1.0, 0), -0.75, table),
               plane_seg(I4, N_WALL, 2.0, rect_xy(-1, 1, -2, 0))], I4)
    return gm


def test_edits_by_id_and_queries():
    gm = make_room()
    assert len(gm) == 3
    tables = gm.horizontal_planes(height_range=(0.6, 0.9))
    assert [e.id for e in tables] == [2]
    assert gm.near(torch.tensor([0.0, -0.8, 1.0]), 0.1) == [2]
    assert set(gm.near(torch.tensor([0.0, -0.7, 1.0]), 1.0)) == {1, 2, 3}
    # move the table 10 cm up
    T = pose(None, (0.0, -0.1, 0.0))
    e = gm.move(2, T)
    assert float(e.params["d"]) == pytest.approx(-0.85)
    assert torch.allclose(e.hull[0].outer[:, 1], torch.full((4,), -0.85, dtype=F64))
    gm.relabel(3, "other")
    assert gm.get(3).cls == SurfaceClass.OTHER
    with pytest.raises(ValueError, match="cls"):
        gm.relabel(3, SurfaceClass.CYLINDER)
    gm.delete(1)
    assert 1 not in gm and len(gm) == 2
    with pytest.raises(KeyError):
        gm.delete(1)
    new = gm.get(2).copy()
    new.id = -1
    nid = gm.add(new)
    assert nid == 4 and len(gm) == 3
    with pytest.raises(ValueError, match="id"):
        gm.add(gm.get(2))
    # relabelled wall is no longer a plane candidate: a new wall view makes a new entry
    gm.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(-0.5, 0.5, -1, 0))], I4)
    assert len(gm) == 4


def test_empty_and_skipped_segments():
    gm = GeometricMap()
    assert gm.insert([], I4) == []
    other = Segment(id=0, cls=SurfaceClass.OTHER, n_pixels=5, centroid=None, params={}, hull=None)
    no_hull = plane_seg(I4, N_WALL, 2.0, rect_xy(0, 1, 0, 1))
    no_hull.hull = None
    tiny = plane_seg(I4, N_WALL, 2.0, rect_xy(0, 1, 0, 1)[:2])
    bad_r = cyl_seg(I4, (0, 0, 1.0), 0.05, cyl_hull((0, 0, 1.0), 0.05, -2, -1, 0, 0.1))
    bad_r.params["radius"] = torch.tensor(-582.0)
    nan_n = plane_seg(I4, N_WALL, 2.0, rect_xy(0, 1, 0, 1))
    nan_n.params["normal"] = torch.tensor([float("nan"), 0, 1.0])
    assert gm.insert([other, no_hull, tiny, bad_r, nan_n], I4) == [None] * 5
    assert len(gm) == 0 and gm.skipped == 2
    assert gm.horizontal_planes() == [] and gm.near(torch.zeros(3), 1.0) == []
    a, c, r = gm.changes_since(0)
    assert a == c == r == []
    assert '"entries":[]' in gm.to_json()


def test_bad_input():
    gm = GeometricMap()
    s = plane_seg(I4, N_WALL, 2.0, rect_xy(0, 1, 0, 1))
    with pytest.raises(ValueError, match="T_wc"):
        gm.insert([s], torch.eye(3, dtype=F64))
    with pytest.raises(TypeError, match="T_wc"):
        gm.insert([s], torch.eye(4, dtype=torch.int64))
    with pytest.raises(TypeError, match="segments"):
        gm.insert(["nope"], I4)
    with pytest.raises(TypeError, match="segments"):
        gm.insert(s, I4)
    from env3d_torch import SegmentationResult

    assert gm.insert(SegmentationResult(labels=None, segments=[s]), I4) == [1]
    bad = plane_seg(I4, N_WALL, 2.0, rect_xy(0, 1, 0, 1))
    del bad.params["normal"]
    with pytest.raises(ValueError, match="normal"):
        gm.insert([bad], I4)
    bad = plane_seg(I4, N_WALL, 2.0, rect_xy(0, 1, 0, 1))
    bad.hull = torch.zeros(4, 2)
    with pytest.raises(ValueError, match="hull"):
        gm.insert([bad], I4)
    with pytest.raises(ValueError, match="alpha_th"):
        GeometricMap(alpha_th=1.5)
    with pytest.raises(ValueError, match="d_th"):
        GeometricMap(d_th=-1)
    with pytest.raises(ValueError, match="T"):
        make_room().move(1, torch.diag(torch.tensor([2.0, 1, 1, 1], dtype=F64)))
    with pytest.raises(TypeError, match="entry"):
        gm.add("x")


# ----------------------------------------------------------------------------- export
def test_json_mesh_png_export(tmp_path: pathlib.Path):
    import open3d as o3d

    gm = make_room()
    o = (0.5, -0.2, 1.0)
    gm.insert([cyl_seg(I4, o, 0.05, cyl_hull(o, 0.05, -2.5, -0.6, -0.2, 0.0), color=(1.0, 0.5, 0.0))], I4)
    text = gm.to_json(tmp_path / "gk.json")
    back = GeometricMap.from_json(text)
    assert [e.id for e in back.entries] == [e.id for e in gm.entries]
    for a, b in zip(gm.entries, back.entries):
        assert a.cls == b.cls and a.n_fusions == b.n_fusions
        for k in a.params:
            assert torch.allclose(a.params[k], b.params[k], atol=1e-4)
    with pytest.raises(ValueError, match="text"):
        GeometricMap.from_json("{bad")
    path = gm.export_mesh(tmp_path / "gk.ply")
    mesh = o3d.io.read_triangle_mesh(str(path))
    assert len(mesh.triangles) > 0
    total = sum(e.area for e in gm.entries)
    assert mesh.get_surface_area() == pytest.approx(total, rel=0.05)
    gm.export_mesh(tmp_path / "gk.glb")
    assert (tmp_path / "gk.glb").stat().st_size > 0
    png = gm.render_png(tmp_path / "gk.png", size=(200, 150))
    import cv2

    img = cv2.imread(str(png))
    assert img.shape == (150, 200, 3) and (img < 250).any()


def test_triangulate_polygon_with_hole():
    outer = np.array([[0, 0], [2, 0], [2, 2], [0, 2]], float)
    hole = np.array([[0.5, 0.5], [0.5, 1.5], [1.5, 1.5], [1.5, 0.5]], float)
    V, T = triangulate_polygon(outer, [hole])
    P = V[T]
    a, b = P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]
    area = 0.5 * np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum()
    assert area == pytest.approx(3.0)


def test_prune_unconfirmed_entries():
    gm = GeometricMap(min_fusions=2, prune_after=1.0)
    a = gm.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(0, 1, 0, 1))], I4, 0.0)[0]
    b = gm.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(3, 4, 0, 1))], I4, 0.5)[0]  # seen once only
    v = gm.version
    gm.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(0.5, 1.5, 0, 1))], I4, 1.0)  # confirms a
    assert a in gm and b in gm  # b is 0.5 s old: not yet due
    gm.insert([], I4, 1.6)
    assert a in gm and b not in gm and gm.pruned == 1
    assert b in gm.changes_since(v)[2]  # the removal is transferred like an operator delete
    keep = GeometricMap()  # default: nothing is pruned
    keep.insert([plane_seg(I4, N_WALL, 2.0, rect_xy(0, 1, 0, 1))], I4, 0.0)
    keep.insert([], I4, 100.0)
    assert len(keep) == 1
    with pytest.raises(ValueError, match="min_fusions"):
        GeometricMap(min_fusions=0)
    with pytest.raises(ValueError, match="prune_after"):
        GeometricMap(prune_after=-1.0)
