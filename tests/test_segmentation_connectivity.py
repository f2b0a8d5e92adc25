"""Segments as 4-connected regions (env3d_torch/segmentation/connectivity.py, ``connected=``)."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from env3d_torch import Frames
from env3d_torch.segmentation import segment
from env3d_torch.segmentation.connectivity import same_label_components, split_disconnected
from env3d_torch.types import SurfaceClass
from test_segmentation import _angle, _cast, _frames


def _pieces_per_label(L: np.ndarray) -> dict:
    """{label: sorted piece sizes} by OpenCV on every label's own mask (the reference)."""
    out = {}
    for s in np.unique(L[L >= 0]):
        n, _, st, _ = cv2.connectedComponentsWithStats((L == s).astype(np.uint8), connectivity=4)
        out[int(s)] = sorted(st[1:, 4].tolist(), reverse=True)
    return out


def test_split_gives_every_large_piece_its_own_id_and_keeps_small_ones():
    L = np.full((20, 30), -1, np.int64)
    L[0:10, 0:10] = 0  # segment 0: 100 px ...
    L[12:20, 0:10] = 0  # ... and 80 px (apart by two free rows) ...
    L[0:2, 20:22] = 0  # ... and 4 px
    L[0:20, 12:18] = 1  # segment 1: one piece of 120 px
    L[10:12, 0:10] = 2  # segment 2 between the two large pieces of 0: 20 px, touching both
    new, parent = split_disconnected(torch.from_numpy(L), torch.tensor([50, 50, 10]))
    N = new.numpy()
    assert new.dtype == torch.int64 and new.shape == (20, 30)
    assert parent.tolist() == [0, 0, 1, 2]  # the pieces of a segment in a row, largest first
    assert (N[0:10, 0:10] == 0).all() and (N[12:20, 0:10] == 1).all()
    assert (N[0:2, 20:22] == 0).all()  # 4 px < 50: stays with the segment's largest piece
    assert (N[0:20, 12:18] == 2).all() and (N[10:12, 0:10] == 3).all()
    assert (N[L < 0] == -1).all()


def test_split_of_connected_segments_returns_the_input():
    L = torch.full((8, 8), -1, dtype=torch.int64)
    L[:, :4] = 0
    L[:, 4:] = 1
    new, parent = split_disconnected(L, torch.tensor([1, 1]))
    assert new is L and parent.tolist() == [0, 1]
    empty, p0 = split_disconnected(torch.full((5, 6), -1, dtype=torch.int64), torch.zeros(0, dtype=torch.long))
    assert (empty == -1).all() and p0.numel() == 0


def test_split_with_an_empty_segment_and_the_counts():
    L = torch.full((10, 12), -1, dtype=torch.int64)
    L[:, :4] = 0
    L[:, 8:] = 0  # segment 0 in two pieces of 40 px; segment 1 has no pixels; segment 2 one piece
    L[0, 5] = 2
    new, parent, cnt = split_disconnected(L, torch.tensor([10, 10, 1]), return_counts=True)
    assert parent.tolist() == [0, 0, 2]
    assert cnt.tolist() == torch.bincount(new[new >= 0]).tolist() == [40, 40, 1]
    _, p2, c2 = split_disconnected(L[:, :6].contiguous(), torch.tensor([10, 10, 1]), return_counts=True)
    assert p2.tolist() == [0, 2] and c2.tolist() == [40, 1]  # the empty segment gets no id


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_split_equals_per_label_components(seed):
    rng = np.random.default_rng(seed)
    # blocky random labels (pieces of every size, many segments in several pieces)
    L = np.repeat(np.repeat(rng.integers(-1, 6, (12, 16)), 4, 0), 5, 1)
    L[rng.random(L.shape) < 0.05] = -1
    ref = _pieces_per_label(L)
    min_px = torch.tensor([1, 5, 10, 20, 1, 40])
    new, parent = split_disconnected(torch.from_numpy(L), min_px)
    N = new.numpy()
    got = {}
    for j, s in enumerate(parent.tolist()):
        got.setdefault(s, []).append(int((N == j).sum()))
    for s, sizes in ref.items():
        big = [z for z in sizes[1:] if z >= int(min_px[s])]
        want = [sizes[0] + sum(z for z in sizes[1:] if z < int(min_px[s]))] + big  # small pieces join the largest
        assert got.get(s, []) == want, (s, got.get(s), want)
    assert ((N >= 0) == (L >= 0)).all()  # no pixel loses its segment
    for j, s in enumerate(parent.tolist()):
        assert (L[N == j] == s).all()  # inside the parent's pixels
    # a new segment in several pieces: its largest piece + pieces below its parent's minimum
    n, cc = same_label_components(N)
    for j, s in enumerate(parent.tolist()):
        sz = sorted(np.bincount(cc[N == j]).tolist(), reverse=True)
        sz = [z for z in sz if z > 0]
        assert all(z < int(min_px[s]) for z in sz[1:]), (j, sz)


def test_same_label_components_separate_touching_segments():
    L = np.array([[0, 0, 1, 1], [0, -1, -1, 1], [0, 0, 0, 0]], np.int64)
    n, cc = same_label_components(L)
    assert n == 3  # background + the 0s (one piece through the bottom row) + the 1s
    assert cc[0, 0] == cc[2, 3] and cc[0, 2] == cc[1, 3] and cc[0, 0] != cc[0, 2] and cc[1, 1] == 0


def test_split_bad_input_names_the_argument():
    L = torch.zeros(4, 4, dtype=torch.int64)
    with pytest.raises(TypeError, match="labels"):
        split_disconnected(L.float(), torch.tensor([1]))
    with pytest.raises(ValueError, match="labels"):
        split_disconnected(L[None], torch.tensor([1]))
    with pytest.raises(TypeError, match="min_px"):
        split_disconnected(L, torch.tensor([1.0]))
    with pytest.raises(ValueError, match="min_px"):
        split_disconnected(L, torch.tensor([[1]]))
    with pytest.raises(ValueError, match="min_px"):
        split_disconnected(L + 1, torch.tensor([1]))  # id 1 has no entry
    with pytest.raises(TypeError, match="connected"):
        segment(_frames(*_pole_scene(0.004)[:2]), connected="yes")


def _pole_scene(width: float):
    """A wall at 2 m behind a vertical pole of ``width`` m at 1 m (1 px at 150 px/m for < 6.7 mm)."""
    wall = ((0, 0, -1.0), 2.0, None, 0)
    pole = ((0, 0, -1.0), 1.0, lambda x: np.abs(x[..., 0] - 0.003) < width / 2, 1)
    return _cast(120, 160, 150.0, [wall, pole], noise=5e-4)


def test_wall_behind_a_thin_pole_is_two_segments_with_their_planes():
    z, K, lab = _pole_scene(0.004)
    assert (lab == 1).any(0).sum() == 1  # the pole is one pixel column
    wall = lab == 0
    joined = segment(_frames(z, K), connected=False)[0]
    Lj = joined.labels.numpy()
    ids = np.unique(Lj[wall & (Lj >= 0)])
    assert len(ids) == 1  # without the split: one segment, in two pieces
    assert same_label_components(np.where(Lj == ids[0], 0, -1))[0] == 3
    res = segment(_frames(z, K))[0]
    L = res.labels.numpy()
    left, right = wall & (np.arange(160)[None] < 80), wall & (np.arange(160)[None] > 80)
    halves = []
    for part in (left, right):
        ids, cnt = np.unique(L[part & (L >= 0)], return_counts=True)
        sid = int(ids[cnt.argmax()])
        assert cnt.max() > 0.95 * part.sum() and ((L == sid) & ~part).sum() == 0
        sg = res.by_id(sid)
        assert sg.cls == SurfaceClass.PLANE and sg.n_pixels == int((L == sid).sum())
        assert _angle(sg.params["normal"].numpy(), (0, 0, -1)) < 1.0 and abs(float(sg.params["d"]) - 2.0) < 3e-3
        xs = sg.hull[:, 0].numpy()
        assert (xs < 0.01).all() if part is left else (xs > -0.005).all()  # each hull in its own half
        halves.append(sid)
    assert halves[0] != halves[1]
    # every segment is one 4-connected piece
    n, _ = same_label_components(L)
    assert n - 1 == len(res.segments) == int(L.max()) + 1


def test_connected_segments_batch_equals_one_by_one():
    z1, K, _ = _pole_scene(0.004)
    z2, _, _ = _pole_scene(0.02)
    fr = Frames.from_depth(torch.from_numpy(np.stack([z1, z2])), torch.from_numpy(np.stack([K, K])))
    both = segment(fr)
    for b, z in enumerate((z1, z2)):
        one = segment(_frames(z, K))[0]
        assert torch.equal(both[b].labels, one.labels)
        assert [s.n_pixels for s in both[b].segments] == [s.n_pixels for s in one.segments]
        for s1, s2 in zip(both[b].segments, one.segments):
            assert torch.allclose(s1.params["normal"], s2.params["normal"]) and math.isclose(float(s1.params["d"]), float(s2.params["d"]))


def test_abw_image_14_strips_apart_from_their_plane_are_regions_of_their_own():
    """ABW 14: two thin strips of the background plane (GT regions 24, 25, rows 10-16) lie apart from
    the plane's large region; as pieces of that segment they missed the Hoover test (T = 0.8)."""
    from env3d_torch import data_root
    from env3d_torch.data import readers
    from env3d_torch.eval import hoover_compare

    root = data_root() / "abw"
    if not (root / "abw.test.14.range").exists():
        pytest.skip(f"data missing: {root / 'abw.test.14.range'}")
    fr, gt = readers.read_abw(root, indices=[14])
    G = gt[0].numpy()
    got = {}
    for c in (False, True):
        L = segment(fr, connected=c)[0].labels.numpy()
        got[c] = hoover_compare(G, L, T=0.8)["correct"]
        if c:
            n, cc = same_label_components(L)
            for j in range(int(L.max()) + 1):  # one piece of >= s_min (150) per segment at most
                sz = np.sort(np.bincount(cc[L == j]))[::-1]
                assert (sz[1:] < 150).all(), (j, sz[:3])
            for g in (24, 25):
                ids, cnt = np.unique(L[G == g], return_counts=True)
                sid = ids[cnt.argmax()]
                assert sid >= 0 and cnt.max() >= 0.8 * (G == g).sum() and cnt.max() >= 0.8 * ((L == sid) & (G >= 10)).sum()
    assert got[True] == got[False] + 2


def test_compiled_labelling_equals_the_opencv_grid(monkeypatch):
    """The compiled two-pass labelling and OpenCV's doubled grid: the same components, numbered
    alike (raster order of their first pixels), with the same labels and sizes; also on a
    checkerboard (every pixel its own component: more provisional ids than the first table holds)."""
    from env3d_torch.segmentation import connectivity as cn, rings as rk

    if not rk.available():
        pytest.skip("numba not importable")
    rng = np.random.default_rng(4)
    cases = [rng.integers(-1, 3, (37, 53)) for _ in range(20)]
    cases += [(np.indices((24, 31)).sum(0) % 2).astype(np.int64), np.full((6, 5), -1), rng.integers(0, 2, (1, 9)),
              rng.integers(0, 2, (9, 1))]
    got = [cn._pieces(np.ascontiguousarray(L, np.int64)) for L in cases]
    monkeypatch.setattr(rk, "available", lambda: False)
    for L, (n, comp, lab, size) in zip(cases, got):
        n2, comp2, lab2, size2 = cn._pieces(np.ascontiguousarray(L, np.int64))
        assert n == n2 and np.array_equal(comp, comp2) and np.array_equal(lab, lab2) and np.array_equal(size, size2)
    assert got[20][0] == 24 * 31 + 1  # the checkerboard: every pixel a component


def _wall_bridge(z: np.ndarray, L: np.ndarray, f: float = 150.0, sigma: float = 1e-3, **kw):
    """A :class:`PlaneBridge` for the segments of ``L`` on the plane z = 2 m (normal (0, 0, -1), d = 2)
    viewed by a pinhole camera (``f`` px, principal point at the image centre); segment 1, if any,
    is the plane z = 2.02 m (a face 2 cm behind)."""
    from env3d_torch.segmentation.connectivity import PlaneBridge

    H, W = z.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    P = np.stack([(u - W / 2) / f * z, (v - H / 2) / f * z, z])
    S = int(L.max()) + 1
    from env3d_torch.segmentation.grg import PLANE, _Models

    models = _Models("cpu")
    for d in [2.0, 2.02, 2.0][:S]:
        models.add(PLANE, torch.tensor([0.0, 0.0, -1.0]), d, torch.zeros(3), 0.0, 0.0, torch.zeros(3), torch.zeros(3, 3), s=sigma)
    opts = dict(k=3.0, gap=2, rms_ratio=1.1)
    opts.update(kw)
    return PlaneBridge(P, z > 0, np.full((H, W), sigma), models, **opts)


def test_bridge_keeps_a_face_seen_past_an_occluders_end_together():
    """One plane in two pieces of 200 px, apart by a 2-row strip of another segment that covers the
    face but for a one-pixel column at its end (GT: one face, the cupboard side panel past a shelf)."""
    H, W = 22, 20
    z = np.full((H, W), 2.0)
    L = np.full((H, W), 0, np.int64)
    L[10:12, :] = 2  # the occluder's pixels (segment 2) ...
    z[10:12, 1:] = 1.5  # ... half a metre in front, but for column 0: the face itself, labelled 2
    B = _wall_bridge(z, L)
    B.models.d[2] = 1.5
    new, parent = split_disconnected(torch.from_numpy(L), torch.tensor([50, 50, 10]), bridge=B)
    N = new.numpy()
    assert parent.tolist() == [0, 2] and (N[L == 0] == 0).all() and (N[L == 2] == 1).all()
    assert (N[10:12, 0] == 1).all()  # the gap's pixels keep their segment
    three = L.copy()
    three[12] = 2  # a 3-row strip: wider than bridge_gap (2 px)
    z3 = z.copy()
    z3[12, 1:] = 1.5
    B3 = _wall_bridge(z3, three)
    B3.models.d[2] = 1.5
    assert split_disconnected(torch.from_numpy(three), torch.tensor([50, 50, 10]), bridge=B3)[1].tolist() == [0, 0, 2]
    B3.gap = 3
    assert split_disconnected(torch.from_numpy(three), torch.tensor([50, 50, 10]), bridge=B3)[1].tolist() == [0, 2]
    plain, p0 = split_disconnected(torch.from_numpy(L), torch.tensor([50, 50, 10]))
    assert p0.tolist() == [0, 0, 2]  # without the bridge: two pieces
    off = split_disconnected(torch.from_numpy(L), torch.tensor([50, 50, 10]), bridge=_wall_bridge(np.where(L == 2, 1.5, 2.0), L))[1]
    assert off.tolist() == [0, 0, 2]  # the occluder everywhere: no on-plane path


@pytest.mark.parametrize("case", ["wide", "behind", "angle", "unlabelled"])
def test_bridge_crosses_only_narrow_on_plane_gaps_between_coplanar_pieces(case):
    H, W = 30, 20
    z = np.full((H, W), 2.0)
    L = np.zeros((H, W), np.int64)
    rows = slice(12, 18) if case == "wide" else slice(14, 16)  # a 6-row or a 2-row gap
    L[rows] = -1  # unlabelled gap pixels on the plane ...
    if case == "behind":  # ... or pixels of a face 2 cm behind (doors before a carcass)
        L[rows] = 1
        z[rows] = 2.02
    B = _wall_bridge(z, L, sigma=2e-3)
    if case == "angle":  # the lower piece tilted by 30 deg about the gap's line: two faces in one model
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        zz = 2.0 + np.tan(np.radians(30.0)) * np.clip(v - 15, 0, None) / 150.0 * 2.0
        B = _wall_bridge(zz, L, sigma=2e-3)
    new, parent = split_disconnected(torch.from_numpy(L), torch.tensor([50, 50]), bridge=B)
    joined = parent.tolist().count(0) == 1
    assert joined == (case == "unlabelled"), parent.tolist()
    if case == "unlabelled":
        assert (new.numpy()[L < 0] == -1).all()  # the gap stays unlabelled


def test_segment_keeps_cupboard_side_panels_seen_past_the_shelves_as_one_segment():
    """Cupboard far (seed 2, structured-light noise): the shelves hide the side panels' inner faces
    but for a strip of a pixel or two at their ends. The bridge keeps each panel one segment: more
    GT regions correct (Hoover, T = 0.8) than with ``bridge_gap=0``, none lost, the same planes."""
    from env3d_torch.data.synthetic import gt_regions, make_preset, render, structured_light_noise
    from env3d_torch.eval import hoover_compare

    r = render(make_preset("cupboard", "far", seed=2), H=480, W=640)
    depth = structured_light_noise(r.depth, torch.Generator().manual_seed(2), normals=r.normals, points=r.points)
    fr = r.frames(depth=depth)
    reg, _ = gt_regions(r, 0, fr.valid[0, 0])
    got = {}
    for gap in (0, 2):
        res = segment(fr, bridge_gap=gap)[0]
        got[gap] = hoover_compare(reg.numpy(), res.labels.numpy(), T=0.8, ignore_below=0)
        if gap:
            panels = [s for s in res.segments if s.cls == SurfaceClass.PLANE and abs(float(s.params["normal"][0])) > 0.99]
            assert len(panels) == 2, [s.n_pixels for s in panels]  # the two side panels, one segment each
            assert all(s.n_pixels > 6000 for s in panels)
    assert got[2]["correct"] >= got[0]["correct"] + 4, (got[0], got[2])
    assert got[2]["over"] == 0 and got[2]["under"] <= got[0]["under"]
    # a batch with another view gives each frame's result of its own
    r0 = render(make_preset("cupboard", "near", seed=2), H=480, W=640)
    d0 = structured_light_noise(r0.depth, torch.Generator().manual_seed(2), normals=r0.normals, points=r0.points)
    fr0 = r0.frames(depth=d0)
    both = segment(Frames.from_depth(torch.cat([fr.depth, fr0.depth]), torch.cat([fr.K, fr0.K])))
    for one, res_b in zip((fr, fr0), both):
        res1 = segment(Frames.from_depth(one.depth, one.K))[0]
        assert torch.equal(res1.labels, res_b.labels)
        assert [s.n_pixels for s in res1.segments] == [s.n_pixels for s in res_b.segments]


def test_piece_stats_compiled_equal_numpy(monkeypatch):
    """The pieces' boxes and point moments of the bridge: one compiled pass and the NumPy form agree."""
    from env3d_torch.segmentation import connectivity as cn, rings as rk

    if not rk.available():
        pytest.skip("numba not importable")
    rng = np.random.default_rng(5)
    L = np.repeat(np.repeat(rng.integers(-1, 4, (9, 11)), 3, 0), 4, 1)
    n, cc, _, size = cn._pieces(np.ascontiguousarray(L, np.int64))
    P = rng.normal(size=(3,) + L.shape).astype(np.float32)
    pieces = np.flatnonzero(size > 0)[1::2]
    box, *m = cn._piece_stats(cc, pieces, n, P)
    mom = list(zip(*m))
    monkeypatch.setattr(rk, "available", lambda: False)
    box2, *m2 = cn._piece_stats(cc, pieces, n, P)
    mom2 = list(zip(*m2))
    assert np.array_equal(box, box2)
    for p, (a, b) in zip(pieces, zip(mom, mom2)):
        ys, xs = np.nonzero(cc == p)
        assert tuple(box[list(pieces).index(p)]) == (ys.min(), ys.max(), xs.min(), xs.max())
        q = P[:, ys, xs].astype(np.float64)
        assert a[0] == b[0] == ys.size
        for u, v, w in ((a[1], b[1], q.sum(1)), (a[2], b[2], q @ q.T)):
            assert np.allclose(u, w) and np.allclose(v, w)


@pytest.mark.parametrize("kw, err", [({"bridge_gap": -1}, ValueError), ({"bridge_gap": 11}, ValueError),
                                      ({"bridge_gap": 1.5}, TypeError), ({"bridge_rms": 0.9}, ValueError),
                                      ({"bridge_rms": "1"}, TypeError), ({"bridge_rms": float("nan")}, ValueError)])
def test_bad_bridge_arguments(kw, err):
    with pytest.raises(err, match=next(iter(kw))):
        segment(_frames(*_pole_scene(0.004)[:2]), **kw)

