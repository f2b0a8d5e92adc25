"""Segment description (issue #5, speed + Table 6.11 hull area): batched plane fits / contour lifting /
colour histograms, hulls on pixel edges, polygon and footprint areas, the circle Gauss-Newton, the
baselines' plane hull areas."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from env3d_torch import Frames, segment
from env3d_torch.segmentation.contours import (footprint_area, hull_area, lift_points, mask_polygons, offset_polygon,
                                               polygon_area)
from env3d_torch.segmentation.describe import describe_frame, dominant_color, dominant_colors, rgb_to_hsv
from env3d_torch.segmentation.grg import FrameSeg
from env3d_torch.segmentation.ransac import fit_plane_pca, ransac_circle, refine_circle

FX, FY, CX, CY = 500.0, 480.0, 79.5, 59.5
H, W = 120, 160


def _K(dt=torch.float64):
    return torch.tensor([[FX, 0, CX], [0, FY, CY], [0, 0, 1]], dtype=dt)


def _plane_points(n, d, dt=torch.float64):
    """Point image ``(3,H,W)`` of the plane ``n . x + d = 0``."""
    v, u = torch.meshgrid(torch.arange(H, dtype=dt), torch.arange(W, dtype=dt), indexing="ij")
    r = torch.stack([(u - CX) / FX, (v - CY) / FY, torch.ones_like(u)])
    n = torch.as_tensor(n, dtype=dt)
    t = -d / (n[:, None, None] * r).sum(0)
    return r * t, t


def _frameseg(labels, types, n=None, d=None):
    S = len(types)
    e = torch.zeros(S, dtype=torch.float64)
    n = torch.zeros(S, 3, dtype=torch.float64) if n is None else n
    fs = FrameSeg(labels, torch.tensor(types, dtype=torch.long), n, e if d is None else d, torch.zeros(S, 3, dtype=torch.float64),
                  e.clone(), {})
    fs.rms = e.clone()
    return fs


# ----------------------------------------------------------------------------------- areas
def test_footprint_area_fronto_parallel_rectangle_exact():
    z = torch.full((H, W), 2.0, dtype=torch.float64)
    m = torch.zeros(H, W, dtype=torch.bool)
    m[20:70, 30:130] = True  # 100 x 50 px at 2 m
    nrm = torch.zeros(3, H, W, dtype=torch.float64)
    nrm[2] = -1
    a = footprint_area(z, _K(), nrm, m)
    exact = (100 * 2.0 / FX) * (50 * 2.0 / FY)
    assert float(a) == pytest.approx(exact, rel=1e-12)
    assert float(footprint_area(z, _K(), nrm, torch.zeros_like(m))) == 0.0


def test_footprint_area_tilted_plane_matches_lifted_pixel_edges():
    n = torch.tensor([0.3, -0.2, -1.0], dtype=torch.float64)
    n = n / n.norm()
    P, z = _plane_points(n, 1.5)
    nrm = n[:, None, None].expand(3, H, W)
    m = torch.zeros(H, W, dtype=torch.bool)
    m[30:90, 40:120] = True
    a = float(footprint_area(z, _K(), nrm, m))
    # exact: the pixel-edge rectangle (u 39.5..119.5, v 29.5..89.5) lifted onto the plane
    uv = np.array([[39.5, 29.5], [119.5, 29.5], [119.5, 89.5], [39.5, 89.5]])
    from env3d_torch.segmentation.contours import lift_plane

    exact = float(polygon_area(lift_plane(uv, _K(), n, torch.tensor(1.5, dtype=torch.float64))))
    assert a == pytest.approx(exact, rel=1e-4)


def test_polygon_area_3d_and_2d_and_gradcheck():
    sq = torch.tensor([[0, 0], [2, 0], [2, 1], [0, 1]], dtype=torch.float64)
    assert float(polygon_area(sq)) == pytest.approx(2.0)
    R = torch.linalg.qr(torch.randn(3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)))[0]
    p3 = torch.cat([sq, torch.zeros(4, 1, dtype=torch.float64)], 1) @ R.T + torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64)
    assert float(polygon_area(p3)) == pytest.approx(2.0, rel=1e-12)
    hole = 0.25 * sq + 0.5
    assert float(hull_area(p3, [torch.cat([hole, torch.zeros(4, 1, dtype=torch.float64)], 1) @ R.T])) == pytest.approx(2.0 - 0.125)
    assert hull_area(None) == 0.0 and float(polygon_area(sq[:2])) == 0.0
    assert torch.autograd.gradcheck(polygon_area, (p3.clone().requires_grad_(True),))


def test_mask_polygons_on_pixel_edges():
    m = np.zeros((60, 80), np.uint8)
    m[10:40, 20:70] = 1  # 50 x 30 px
    m[20:26, 30:42] = 0  # a 12 x 6 hole
    p, holes = mask_polygons(m, edge_px=0.5)
    assert float(polygon_area(torch.tensor(p))) == pytest.approx(1500.0)  # 50 x 30 px exactly
    assert p[:, 0].min() == 19.5 and p[:, 0].max() == 69.5 and p[:, 1].min() == 9.5 and p[:, 1].max() == 39.5
    assert len(holes) == 1  # 72 px: within the Douglas-Peucker tolerance (perimeter x eps / 2) ...
    assert 72.0 - 36 * 1.5 / 2 <= float(polygon_area(torch.tensor(holes[0]))) <= 72.0
    _, holes = mask_polygons(m, eps_px=0.4, edge_px=0.5)  # ... and on its pixel edges up to the 4 corners the trace cuts
    assert 69.0 <= float(polygon_area(torch.tensor(holes[0]))) <= 72.0
    p0, _ = mask_polygons(m, edge_px=0)  # the traced pixel centres: half a pixel short all round
    assert float(polygon_area(torch.tensor(p0.astype(np.float64)))) == pytest.approx(49 * 29)
    assert offset_polygon(np.array([[0, 0], [1, 0], [1, 1], [0, 1]]), -1.0) is None


def test_mask_polygons_default_edge_traces_twice_the_resolution():
    """edge_px = 0.25 (the default) traces the mask at twice the resolution: for axis-aligned
    boundaries exactly the 1/4 px offset of the traced centres (outer contour out, hole into the
    hole); on a blob the area agrees with the offset polygon's to a fraction of its perimeter."""
    m = np.zeros((60, 80), np.uint8)
    m[10:40, 20:70] = 1  # 50 x 30 px
    m[20:26, 30:42] = 0  # a 12 x 6 hole
    p, holes = mask_polygons(m)
    assert p.dtype == np.float64
    assert p[:, 0].min() == 19.75 and p[:, 0].max() == 69.25 and p[:, 1].min() == 9.75 and p[:, 1].max() == 39.25
    assert float(polygon_area(torch.tensor(p))) == pytest.approx(49.5 * 29.5)
    assert len(holes) == 1
    h = holes[0]  # the traced hole (bordering pixel centres 29..42, 19..26) moved 1/4 px into the hole
    assert h[:, 0].min() == 29.25 and h[:, 0].max() == 41.75 and h[:, 1].min() == 19.25 and h[:, 1].max() == 25.75
    # its area: at most the moved rectangle's, at least that less the thinning's corner cuts
    assert 12.5 * 6.5 - 38 * 1.5 / 2 <= float(polygon_area(torch.tensor(h))) <= 12.5 * 6.5
    ref, _ = mask_polygons(m, edge_px=0.2500001)  # the polygon offset of the coarse trace: the same outer contour
    assert float(polygon_area(torch.tensor(ref))) == pytest.approx(49.5 * 29.5, abs=1e-3)
    yy, xx = np.mgrid[0:100, 0:120]
    blob = ((((xx - 60) / 35.0) ** 2 + ((yy - 50) / 22.0) ** 2) < 1 + 0.2 * np.sin(7 * np.arctan2(yy - 50, xx - 60))).astype(np.uint8)
    a2 = float(polygon_area(torch.tensor(mask_polygons(blob)[0])))
    a1 = float(polygon_area(torch.tensor(mask_polygons(blob, edge_px=0.2500001)[0])))
    perim = float(cv2.arcLength(mask_polygons(blob, edge_px=0)[0].astype(np.float32).reshape(-1, 1, 2), True))
    assert abs(a2 - a1) <= 0.1 * perim  # within a tenth of a pixel along the boundary
    assert a2 > float(polygon_area(torch.tensor(mask_polygons(blob, edge_px=0)[0].astype(np.float64))))  # outside the centres
    # holes below min_area_px (px^2 of the moved hole polygon) are dropped
    assert mask_polygons(m, min_area_px=12.5 * 6.5 + 1)[1] == []


def test_mask_polygons_derived_fine_trace_equals_the_2x_trace(monkeypatch):
    """Large masks derive the contours of the 2x trace from their own trace (numba): the polygons
    and holes are the same arrays as the 2x trace's, on random masks with holes, spikes, diagonal
    links and lone pixels, for several tolerances and hole sizes; and the derived chains are
    cv2's 2x chains point for point (start, order, CHAIN_APPROX_SIMPLE compression), with twice
    the contour areas exact."""
    from env3d_torch.segmentation import contours as ct, rings as rk

    if not rk.available():
        pytest.skip("numba not available: only the 2x trace runs")

    def poly(mask, fine, **kw):
        monkeypatch.setattr(ct, "_FINE_FROM_PX", 0 if fine else 10 ** 12)
        return mask_polygons(mask, **kw)

    rng = np.random.default_rng(7)
    n_holes = 0
    for _ in range(600):
        H_, W_ = (int(v) for v in rng.integers(1, 50, 2))
        m = rng.random((H_, W_)) < rng.uniform(0.1, 0.97)
        if rng.random() < 0.6:
            m = cv2.GaussianBlur(m.astype(np.float32) * 255, (5, 5), 0) > rng.uniform(30, 220)
        kw = dict(eps_px=float(rng.choice([0.5, 1.5, 3.0])), min_area_px=float(rng.choice([0.0, 4.0, 10.0])))
        p1, h1 = poly(m, True, **kw)
        p2, h2 = poly(m, False, **kw)
        assert (p1 is None) == (p2 is None)
        if p1 is not None:
            assert p1.dtype == p2.dtype and np.array_equal(p1, p2)
        assert len(h1) == len(h2) and all(np.array_equal(a, b) for a, b in zip(h1, h2))
        n_holes += len(h1)
        # the chains themselves, against cv2's trace of the 2x image
        mm = cv2.morphologyEx(cv2.copyMakeBorder(m.astype(np.uint8), 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0), cv2.MORPH_CLOSE,
                              np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
        cs, hier = cv2.findContours(mm, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
        if not cs:
            continue
        chains, offs, area2, ok = rk._fine_chains_kernel(np.concatenate(cs).reshape(-1, 2), np.array([len(c) for c in cs], np.int64),
                                                         hier[0], np.full((len(cs), 2), -2, np.int64))
        assert ok
        c2, hier2 = cv2.findContours(cv2.resize(mm, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST), cv2.RETR_CCOMP,
                                     cv2.CHAIN_APPROX_SIMPLE, offset=(-2, -2))
        assert len(c2) == len(cs) and np.array_equal(hier2, hier)
        for k, c in enumerate(c2):
            assert np.array_equal(chains[offs[k]:offs[k + 1]], c[:, 0, :])
            assert area2[k] == 2 * cv2.contourArea(c)
    assert n_holes > 50  # the random masks did hold holes

def test_label_polygons_equal_mask_polygons_per_label(monkeypatch):
    """All labels' hulls in one mosaic trace: for every label the same outer polygon and holes as
    mask_polygons of its own box mask, on random label images with many labels, pieces, holes and
    one-pixel specks (so the masks' closings and traces must not reach across tiles); labels
    without pixels in their box give (None, []); the NumPy fallback (no numba) gives the same."""
    from env3d_torch.segmentation import contours as ct, rings as rk

    rng = np.random.default_rng(3)
    n = 0
    for trial in range(120):
        H_, W_ = (int(v) for v in rng.integers(10, 100, 2))
        S_ = int(rng.integers(1, 12))
        key = np.kron(rng.integers(0, S_ + 1, (H_ // 4 + 1, W_ // 4 + 1)), np.ones((4, 4), np.int64))[:H_, :W_]
        key = np.where(rng.random((H_, W_)) < 0.15, rng.integers(0, S_ + 1, (H_, W_)), key)
        boxes, ids = [], []
        for k in range(S_):
            rr, cc = np.nonzero(key == k + 1)
            if rr.size == 0:
                boxes.append((0, 0, 1, 1))  # an empty box: no contour
            else:
                boxes.append((int(cc.min()), int(rr.min()), int(np.ptp(cc)) + 1, int(np.ptp(rr)) + 1))
            ids.append(k)
        got = ct.label_polygons(key, boxes, ids, 1.5, 4.0)
        assert sorted(got) == ids
        for k in ids:
            c0, r0, w, h = boxes[k]
            p1, h1 = got[k]
            p2, h2 = mask_polygons(key[r0:r0 + h, c0:c0 + w] == k + 1, 1.5, min_area_px=4.0)
            assert (p1 is None) == (p2 is None)
            if p1 is not None:
                assert np.array_equal(p1, p2)
                n += 1
            assert len(h1) == len(h2) and all(np.array_equal(a, b) for a, b in zip(h1, h2))
        if trial < 10:  # the fallback without numba: one mask at a time
            monkeypatch.setattr(rk, "available", lambda: False)
            fb = ct.label_polygons(key, boxes, ids, 1.5, 4.0)
            monkeypatch.undo()
            for k in ids:
                assert (fb[k][0] is None) == (got[k][0] is None)
                if fb[k][0] is not None:
                    assert np.array_equal(fb[k][0], got[k][0])
    assert n > 300
    assert ct.label_polygons(np.zeros((4, 4), np.int64), [], []) == {}


def test_non_plane_hull_vertices_are_points_of_their_segment():
    """The hull of a segment without a plane (an "other" segment, a cylinder) is lifted from the
    point image: every vertex takes the point of a pixel of its own segment, also on the left and
    top edges (the 1/4 px edge offset puts those vertices left of / above the boundary pixels) and
    where the mask's closing filled a notch, never the camera centre of a pixel without depth nor
    a point of the neighbouring segment."""
    P, _ = _plane_points([0.1, -0.2, -1.0], 1.5)
    z0 = P[2].clone()
    L = torch.full((H, W), -1, dtype=torch.long)
    L[30:80, 40:110] = 0  # "other"
    L[30:80, 110:130] = 1  # a plane right of it
    L[50, 40] = -1  # a one-pixel notch on the left edge (the closing fills it)
    P = torch.where((L >= 0)[None], P, torch.zeros_like(P))  # no depth outside the segments
    P[:, 30:80, 110:130] *= 1.2  # the plane lies behind
    P[:, 50, 40] = 0.0  # the notch pixel has no depth
    fs = _frameseg(L, [5, 0], n=torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]], dtype=torch.float64),
                   d=torch.tensor([0.0, 1.8], dtype=torch.float64))
    s = describe_frame(fs, P, _K())[0]
    assert s.hull is not None and s.hull.shape[0] >= 4
    seg_pts = P[:, L == 0].T
    d = torch.cdist(s.hull, seg_pts).min(1).values
    assert float(d.max()) == 0.0  # every vertex is a point of the segment
    assert bool((s.hull[:, 2] > 0).all())
    # the rounding of lift_points alone: to the nearest pixel, clipped to the image
    q = lift_points(np.array([[39.75, 29.75], [-0.4, 200.0]]), P)
    assert torch.equal(q[0], P[:, 30, 40]) and torch.equal(q[1], P[:, H - 1, 0])


def test_describe_frame_hull_area_exact_fronto_parallel_rectangle():
    """A fronto-parallel 100 x 50 px rectangle at 2 m: the lifted hull encloses exactly its area."""
    P, z = _plane_points([0, 0, -1.0], 2.0)
    L = torch.full((H, W), -1, dtype=torch.long)
    L[20:70, 30:130] = 0
    fs = _frameseg(L, [0])
    s = describe_frame(fs, P, _K(), edge_px=0.5)[0]
    exact = (100 * 2.0 / FX) * (50 * 2.0 / FY)
    assert float(hull_area(s.hull, s.holes)) == pytest.approx(exact, rel=1e-9)
    s = describe_frame(fs, P, _K())[0]  # default: 0.25 px towards the edges (the measured unbiased offset)
    assert float(hull_area(s.hull, s.holes)) == pytest.approx(exact * 99.5 * 49.5 / 5000, rel=1e-9)
    assert torch.allclose(s.params["normal"], torch.tensor([0, 0, -1.0], dtype=torch.float64), atol=1e-9)
    assert float(s.params["d"]) == pytest.approx(2.0) and s.n_pixels == 5000


def test_segment_hull_area_of_a_board():
    """End to end: a 0.4 x 0.3 m board 1 m in front of a wall; the GRG hull area within 2 %."""
    from env3d_torch.segmentation.contours import hull_area as ha

    z = torch.full((H, W), 3.0, dtype=torch.float64)
    z[30:90, 40:120] = 1.0  # 80 x 60 px at 1 m
    fr = Frames.from_depth(z[None].float(), _K(torch.float32)[None])
    res = segment(fr)[0]
    sid = int(torch.mode(res.labels[30:90, 40:120].reshape(-1)).values)
    s = res.by_id(sid)
    exact = (80 / FX) * (60 / FY)
    assert int(s.cls) == 0 and float(ha(s.hull, s.holes)) == pytest.approx(exact, rel=0.02)


# ------------------------------------------------------------------------------ description
def test_describe_frame_planes_match_single_fits_and_keep_gradients():
    n1 = torch.tensor([0.2, -0.1, -1.0], dtype=torch.float64)
    n1 = n1 / n1.norm()
    P1, _ = _plane_points(n1, 1.2)
    P2, _ = _plane_points([0.0, 0.0, -1.0], 2.5)
    P = torch.where(torch.arange(W)[None, None] < 80, P1, P2).clone().requires_grad_(True)
    L = torch.where(torch.arange(W)[None] < 80, 0, 1).expand(H, W).clone()
    L[:5] = -1
    L[:, 100:104] = 2  # a label of type "other"
    fs = _frameseg(L, [0, 0, 5])
    segs = describe_frame(fs, P, _K(), hulls=False)
    assert [s.id for s in segs] == [0, 1, 2] and [s.n_pixels for s in segs] == [int((L == k).sum()) for k in range(3)]
    for s, (nn, d) in zip(segs[:2], ((n1, 1.2), (torch.tensor([0, 0, -1.0], dtype=torch.float64), 2.5))):
        assert torch.allclose(s.params["normal"], nn, atol=1e-9) and float(s.params["d"].detach()) == pytest.approx(d, abs=1e-9)
        pts = P.detach().reshape(3, -1)[:, (L == s.id).reshape(-1)].T
        n_ref, d_ref, c_ref, _ = fit_plane_pca(pts)
        assert torch.allclose(s.params["normal"], n_ref, atol=1e-9) and torch.allclose(s.centroid, c_ref, atol=1e-12)
    assert segs[2].params == {} and segs[2].hull is None
    loss = sum(s.params["d"] + s.centroid.sum() for s in segs[:2])
    loss.backward()
    assert P.grad is not None and torch.isfinite(P.grad).all() and float(P.grad.abs().sum()) > 0


def test_describe_frame_empty_and_empty_labels():
    L = torch.full((H, W), -1, dtype=torch.long)
    P, _ = _plane_points([0, 0, -1.0], 2.0)
    assert describe_frame(_frameseg(L, []), P, _K()) == []
    L[10:20, 10:20] = 1  # label 0 has no pixels: skipped
    segs = describe_frame(_frameseg(L, [0, 0]), P, _K(), color=torch.rand(3, H, W, dtype=torch.float64))
    assert [s.id for s in segs] == [1] and segs[0].color.shape == (3,)


# ----------------------------------------------------------------------------------- colour
def test_rgb_to_hsv_opencv_matches_torch_formula():
    g = torch.Generator().manual_seed(1)
    rgb = torch.rand(3, 20, 30, generator=g)
    h1, s1, v1 = rgb_to_hsv(rgb)  # OpenCV path (CPU image)
    h2, s2, v2 = rgb_to_hsv(rgb.reshape(3, -1))  # torch formula
    assert torch.allclose(h1.reshape(-1), h2, atol=1e-5) and torch.allclose(s1.reshape(-1), s2, atol=1e-5)
    assert torch.allclose(v1.reshape(-1), v2)


def test_dominant_colors_batched_equals_one_by_one_and_image_path():
    g = torch.Generator().manual_seed(2)
    base = torch.tensor([[0.8, 0.1, 0.1], [0.1, 0.7, 0.2], [0.2, 0.3, 0.9]])
    L = torch.randint(-1, 3, (H, W), generator=g)
    col = (base[L.clamp_min(0)].permute(2, 0, 1) + 0.05 * torch.rand(3, H, W, generator=g)).clamp(0, 1)
    flat = L.reshape(-1)
    rgb = col.reshape(3, -1)
    sel = flat >= 0
    batched = dominant_colors(rgb[:, sel], flat[sel], 3)
    for k in range(3):
        one = dominant_color(rgb[:, flat == k].T)
        assert torch.allclose(batched[k], one, atol=1e-5)
        assert float((batched[k] - base[k]).abs().max()) < 0.15  # hue bin centre, mean S and V
    fs = _frameseg(L, [5, 5, 5])
    P, _ = _plane_points([0, 0, -1.0], 2.0, torch.float32)
    segs = describe_frame(fs, P, _K(torch.float32), color=col, hulls=False)
    for s in segs:
        assert torch.allclose(s.color, batched[s.id], atol=1e-5)


# ----------------------------------------------------------------------------------- circle
def test_refine_circle_early_stop_same_fit_and_gradcheck():
    g = torch.Generator().manual_seed(0)
    t = torch.rand(300, generator=g, dtype=torch.float64) * 3
    xy = torch.stack([0.2 + 0.05 * t.cos(), -0.3 + 0.05 * t.sin()], 1) + 1e-3 * torch.randn(300, 2, generator=g, dtype=torch.float64)
    c0, r0 = torch.tensor([0.21, -0.29], dtype=torch.float64), torch.tensor(0.045, dtype=torch.float64)
    ca, ra = refine_circle(xy, c0, r0, iters=8)
    cb, rb = refine_circle(xy, c0, r0, iters=8, step_tol=1e-9)
    assert torch.allclose(ca, cb, atol=1e-9) and abs(float(ra - rb)) < 1e-9
    assert torch.autograd.gradcheck(lambda p: torch.cat(refine_circle(p, c0, r0, iters=3, step_tol=1e-12)[:1] +
                                                        (refine_circle(p, c0, r0, iters=3)[1][None],)),
                                    (xy[:20].clone().requires_grad_(True),))
    c, r, inl = ransac_circle(xy, 3e-3, generator=torch.Generator().manual_seed(0))
    assert abs(float(r) - 0.05) < 1e-3 and float((c - torch.tensor([0.2, -0.3], dtype=torch.float64)).norm()) < 1e-3
    assert int(inl.sum()) > 280


# -------------------------------------------------------------------------------- baselines
def test_baseline_hull_areas_on_a_plane():
    pytest.importorskip("open3d")
    from env3d_torch.segmentation.baselines import (alpha_shape_area, convex_hull_area, ers_segment,
                                                     o3d_plane_loop, o3d_planar_patches)

    xy = np.stack(np.meshgrid(np.linspace(0, 0.4, 41), np.linspace(0, 0.3, 31)), -1).reshape(-1, 2)
    pts = np.c_[xy, np.full(len(xy), 1.0)]
    n = np.array([0, 0, -1.0])
    assert convex_hull_area(pts, n) == pytest.approx(0.12)
    assert alpha_shape_area(pts, n, 0.05) == pytest.approx(0.12, rel=1e-6)
    keep = ~((xy[:, 0] > 0.1) & (xy[:, 0] < 0.3) & (xy[:, 1] > 0.1) & (xy[:, 1] < 0.2))  # a 0.2 x 0.1 hole
    assert alpha_shape_area(pts[keep], n, 0.02) == pytest.approx(0.12 - 0.21 * 0.11, rel=0.05)
    assert convex_hull_area(pts[:2], n) == 0.0 and alpha_shape_area(pts[:2], n) == 0.0
    P, _ = _plane_points([0, 0, -1.0], 2.0)
    P = P.permute(1, 2, 0).numpy() + np.random.default_rng(0).normal(0, 0.002, (H, W, 3))  # (patches need noise)
    V = np.ones((H, W), bool)
    exact = (W * 2.0 / FX) * (H * 2.0 / FY)
    for f, tol in ((o3d_plane_loop, 0.05), (ers_segment, 0.15), (o3d_planar_patches, 0.1)):
        lab, planes = f(P, V, return_planes=True)
        assert lab.shape == (H, W) and len(planes) >= 1
        k = np.bincount(lab[lab >= 0]).argmax()
        assert planes[k]["normal"][2] < -0.999 and planes[k]["d"] == pytest.approx(2.0, abs=0.01)  # towards the camera
        assert planes[k]["area"] == pytest.approx(exact, rel=tol)
        assert isinstance(f(P, V), np.ndarray)


def test_describe_frame_mask_path_equals_sort_path(monkeypatch):
    """A few labels are gathered by their masks, many by one label sort: the same records."""
    import env3d_torch.segmentation.describe as D

    g = torch.Generator().manual_seed(3)
    P, _ = _plane_points([0.1, 0.2, -1.0], 2.0)
    P = P + 1e-3 * torch.randn(P.shape, generator=g, dtype=torch.float64)
    L = (torch.arange(H)[:, None] // 30) * 4 + torch.arange(W)[None] // 40  # 16 blocks
    L[L == 5] = -1
    col = torch.rand(3, H, W, generator=g, dtype=torch.float64)
    for types in ([0, 5, 0, 0], [0] * 16):
        fs = _frameseg(L.clamp_max(len(types) - 1) if len(types) < 16 else L, types)
        recs = []
        for few in (0, 64):
            monkeypatch.setattr(D, "_FEW", few)
            recs.append(describe_frame(fs, P, _K(), color=col))
        for a, b in zip(*recs):
            assert (a.id, a.n_pixels, a.cls) == (b.id, b.n_pixels, b.cls)
            assert torch.equal(a.centroid, b.centroid) and torch.equal(a.color, b.color)
            assert all(torch.allclose(a.params[k], b.params[k], atol=1e-12) for k in a.params)
            assert torch.equal(a.hull, b.hull)
        assert len(recs[0]) == len(recs[1]) == len(set(fs.labels[fs.labels >= 0].tolist()))


def _strip_points(n=800, width=0.03, length=0.5, z0=2.0, sigma_a=1.425e-3, seed=0):
    """Points of a vertical strip facing the camera (normal (0,0,-1) tilted 20 deg about y) at
    ``z0`` m, ``width`` m wide, with depth noise along the rays (structured-light model)."""
    g = torch.Generator().manual_seed(seed)
    a = math.radians(20.0)
    nrm = torch.tensor([math.sin(a), 0.0, -math.cos(a)], dtype=torch.float64)
    u = torch.tensor([math.cos(a), 0.0, math.sin(a)], dtype=torch.float64)
    v = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    c = torch.tensor([0.1, 0.0, z0], dtype=torch.float64)
    s = (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * width
    t = (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * length
    q = c + s[:, None] * u + t[:, None] * v  # (n,3) on the plane
    sig = sigma_a * q[:, 2] ** 2
    p = q + (torch.randn(n, generator=g, dtype=torch.float64) * sig)[:, None] * q / q[:, 2:3]
    return p, sig, nrm


def test_errors_in_variables_plane_of_a_narrow_strip():
    """A 3 cm strip at 2 m with Kinect noise (sigma 5.7 mm): PCA tilts the normal towards the strip's
    narrow direction; the noise-aware fit (generalised eigenproblem with the ray-noise scatter)
    recovers it, and a wrong noise scale changes nothing."""
    from env3d_torch.segmentation.describe import _planes_from_cov

    errs_pca, errs_eiv = [], []
    for seed in range(5):
        p, sig, n_gt = _strip_points(seed=seed)
        cen = p.mean(0)
        D = p - cen
        C = (D.T @ D / p.shape[0])[None]
        r = p / p[:, 2:3] * sig[:, None]
        S = (r.T @ r / p.shape[0])[None]
        n0 = _planes_from_cov(C, cen[None])[0][0]
        n1, d1, _ = _planes_from_cov(C, cen[None], S)
        n2 = _planes_from_cov(C, cen[None], 7.0 * S)[0][0]
        assert torch.allclose(n1[0], n2, atol=1e-9)  # scale invariant
        assert float((n1[0] * cen).sum()) < 0  # towards the camera
        assert abs(float(d1[0] + n1[0] @ cen)) < 1e-12
        errs_pca.append(math.acos(min(1.0, abs(float(n0 @ n_gt)))))
        errs_eiv.append(math.acos(min(1.0, abs(float(n1[0] @ n_gt)))))
    assert np.mean(errs_pca) > 0.2  # the strip is only ~1.5 noise widths wide: PCA fails
    assert np.mean(errs_eiv) < 0.06 and np.mean(errs_eiv) < 0.25 * np.mean(errs_pca)


def test_errors_in_variables_plane_gradcheck():
    from env3d_torch.segmentation.describe import _planes_from_cov

    p, sig, _ = _strip_points(n=20, width=0.2, seed=3)
    p = p.clone().requires_grad_(True)

    def f(q):
        cen = q.mean(0)
        D = q - cen
        C = (D.T @ D / q.shape[0])[None]
        r = q / q[:, 2:3] * (1.425e-3 * q[:, 2:3] ** 2)
        S = (r.T @ r / q.shape[0])[None]
        n, d, _ = _planes_from_cov(C, cen[None], S)
        return torch.cat([n[0], d])

    assert torch.autograd.gradcheck(f, (p,))


def test_trimmed_plane_of_a_strip_with_a_foreign_band():
    """The 3 cm strip at 2 m plus 30 points of another surface along one edge, 5-10 noise widths
    behind it (a band of a neighbouring face, the floor at a leg's foot): they tilt the plain
    (errors-in-variables) fit by > 0.2 rad; the trimmed fit (pixels beyond 3 noise units left out)
    recovers the strip's normal, stays differentiable, and changes nothing on the clean strip."""
    from env3d_torch.segmentation.describe import _planes_from_cov, _trimmed_planes

    sig_of = lambda z: 1.425e-3 * z * z  # noqa: E731

    def fits(p):
        P = p.T.contiguous().requires_grad_(True)
        cen = P.mean(1)
        D = P - cen[:, None]
        C = (D @ D.T / P.shape[1])[None]
        r = P.detach() / P.detach()[2:3] * sig_of(P.detach()[2:3])
        S = (r @ r.T / P.shape[1])[None]
        n0, d0, _ = _planes_from_cov(C, cen[None], S)
        N = P.shape[1]
        n1, d1 = _trimmed_planes(P, np.array([0]), np.array([N]), C, cen[None], S, n0, d0, sig_of, 3.0)
        return P, n0[0], n1[0], d1[0]

    ang = lambda a, b: math.acos(min(1.0, abs(float(a.detach() @ b))))  # noqa: E731
    for seed in range(5):
        p, _, n_gt = _strip_points(seed=seed)
        g = torch.Generator().manual_seed(100 + seed)
        q = p[p[:, 0].argsort()[-30:]].clone()  # the 30 points of the strip's +x edge, moved behind it
        q = q + (-(5 + 5 * torch.rand(30, generator=g, dtype=torch.float64)) * sig_of(q[:, 2]))[:, None] * q / q[:, 2:3]
        P, n0, n1, d1 = fits(torch.cat([p, q]))
        assert ang(n0, n_gt) > 0.2 and ang(n1, n_gt) < 0.03
        assert float((n1.detach() * P.detach()[:, :800].mean(1)).sum() + d1.detach()) == pytest.approx(0.0, abs=2e-3)  # d through the strip
        (n1.sum() + d1).backward()
        assert torch.isfinite(P.grad).all() and float(P.grad.abs().max()) > 0
        _, n0c, n1c, _ = fits(p)
        assert ang(n1c, n0c.detach()) < 0.02  # a clean strip: (almost) the plain fit


def test_compiled_plane_fits_equal_the_tensor_fits(monkeypatch):
    """Without gradients on the CPU the plane fits run compiled in float64 (_planes_from_cov,
    _trimmed_planes): the same normals, offsets and eigenvalues as the tensor path, PCA and
    errors-in-variables, rows without a noise scatter, in the inputs' dtype; with gradients the
    tensor path runs (the graph is kept)."""
    from env3d_torch.segmentation import describe as de

    g = torch.Generator().manual_seed(11)
    A = torch.randn(40, 3, 3, generator=g, dtype=torch.float64)
    C = A @ A.transpose(1, 2)
    C[:, 2, 2] *= 1e-4  # plane-like scatters
    cen = torch.randn(40, 3, generator=g, dtype=torch.float64)
    cen[:, 2] = cen[:, 2].abs() + 1.0
    B = torch.randn(40, 3, 3, generator=g, dtype=torch.float64)
    S = 1e-6 * B @ B.transpose(1, 2)
    S[:4] = 0  # no noise scatter: the PCA normal
    got = [de._planes_from_cov(C, cen, S), de._planes_from_cov(C, cen), de._planes_from_cov(C.float(), cen.float(), S.float())]
    monkeypatch.setattr(de, "_COMPILED_FITS", False)
    want = [de._planes_from_cov(C, cen, S), de._planes_from_cov(C, cen), de._planes_from_cov(C.float(), cen.float(), S.float())]
    for a, b, tol in zip(got, want, (1e-12, 1e-12, 1e-4)):
        for x, y in zip(a, b):
            assert x.dtype == y.dtype and x.shape == y.shape
            assert torch.allclose(x, y, atol=tol, rtol=0)
    # the trimmed fit of a strip with a foreign band: compiled (no gradients) = tensor path
    sig_of = lambda z: 1.425e-3 * z * z  # noqa: E731
    p, _, _ = _strip_points(seed=2)
    q = p[p[:, 0].argsort()[-30:]].clone()
    q = q - (7 * sig_of(q[:, 2]))[:, None] * q / q[:, 2:3]
    P = torch.cat([p, q]).T.contiguous()
    cen1 = P.mean(1)
    D = P - cen1[:, None]
    C1 = (D @ D.T / P.shape[1])[None]
    r = P / P[2:3] * sig_of(P[2:3])
    S1 = (r @ r.T / P.shape[1])[None]
    lo, hi = np.array([0]), np.array([P.shape[1]])
    n0, d0, _ = de._planes_from_cov(C1, cen1[None], S1)
    outs = []
    for compiled in (True, False):
        monkeypatch.setattr(de, "_COMPILED_FITS", compiled)
        outs.append(de._trimmed_planes(P, lo, hi, C1, cen1[None], S1, n0, d0, sig_of, 3.0))
    assert torch.allclose(outs[0][0], outs[1][0], atol=1e-10) and torch.allclose(outs[0][1], outs[1][1], atol=1e-10)
    monkeypatch.setattr(de, "_COMPILED_FITS", True)
    Pg = P.clone().requires_grad_(True)
    n1, d1, _ = de._planes_from_cov(C1 + 0 * Pg.sum(), cen1[None], S1)  # a graph through C: the tensor path
    assert n1.requires_grad and d1.requires_grad


def test_compiled_segment_moments_equal_the_tensor_fits():
    """describe_frame's compiled centroids and plane scatters (CPU, no gradients) are the per-segment
    mean and scatter of the label-sorted points: empty segments stay zero, scatters only where asked."""
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.describe import _cov3, segment_moments

    if not rk.available():
        pytest.skip("numba not importable")
    g = torch.Generator().manual_seed(5)
    cnt = [40, 0, 7, 1, 300]
    X = torch.randn(3, sum(cnt), generator=g, dtype=torch.float64) * torch.tensor([[0.5], [0.2], [2.0]], dtype=torch.float64)
    st = np.concatenate([[0], np.cumsum(cnt)]).astype(np.int64)
    cov = np.array([True, True, False, True, True])
    cen, C = segment_moments(X.numpy(), st, cov)
    assert cen.shape == (5, 3) and C.shape == (5, 3, 3)
    for k in range(5):
        q = X[:, st[k]:st[k + 1]]
        if q.shape[1] == 0:
            assert (cen[k] == 0).all() and (C[k] == 0).all()
            continue
        assert np.allclose(cen[k], q.mean(1).numpy(), rtol=0, atol=1e-12)
        if cov[k]:
            assert np.allclose(C[k], _cov3(q, q.mean(1)).numpy(), rtol=0, atol=1e-12)
        else:
            assert (C[k] == 0).all()
    # float32 points: float64 sums, the same values to float32 rounding
    cen32, C32 = segment_moments(X.float().numpy(), st, cov)
    assert np.allclose(cen32, cen, atol=1e-6) and np.allclose(C32, C, atol=1e-5)


def test_offset_polygon_integer_and_float_input_agree():
    """Integer polygons (traced contours) are scaled exactly; the same offset as their float form."""
    sq = np.array([[0, 0], [10, 0], [10, 4], [0, 4]], np.int32)
    a, b = offset_polygon(sq, 0.25), offset_polygon(sq.astype(np.float64), 0.25)
    assert np.array_equal(a, b)
    assert polygon_area(torch.from_numpy(a)) == pytest.approx(10.5 * 4.5)
    assert offset_polygon(sq, -3.0) is None  # shrunk away


def test_compiled_noise_scatters_equal_the_tensor_formula():
    """The planes' noise scatters ``mean (w p)(w p)^T`` of the compiled path (describe_frame on the
    CPU without gradients) equal the tensor formula, group by group; an empty group stays zero."""
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.describe import _noise_scatter_kernel

    if not rk.available():
        pytest.skip("numba not importable")
    g = torch.Generator().manual_seed(6)
    X = torch.rand(3, 500, generator=g, dtype=torch.float64) + torch.tensor([[0.0], [0.0], [1.0]], dtype=torch.float64)
    w = 1e-3 * X[2] ** 2 / X[2]
    offs = np.array([0, 120, 120, 499, 500], np.int64)
    S = _noise_scatter_kernel(X.numpy(), w.numpy(), offs)
    for j in range(4):
        q = X[:, offs[j]:offs[j + 1]] * w[offs[j]:offs[j + 1]]
        ref = q @ q.T / q.shape[1] if q.shape[1] else torch.zeros(3, 3, dtype=torch.float64)
        assert np.allclose(S[j], ref.numpy(), rtol=1e-12, atol=0)


@pytest.mark.parametrize("sizes", [(120, 0, 379, 1), (9000, 300, 1200)])
def test_fused_plane_noise_scatters_equal_the_gathered_ones(sizes):
    """describe._plane_noise_scatters_kernel (the subsamples read in place) against the route it
    replaces: the same regular subsamples (every ``n // 4096``-th point) gathered as float64, the
    noise model's compiled weights ``sigma(z) / z`` (its ramp form when the subsamples hold more
    than 4096 values) and _noise_scatter_kernel; exactly equal, with float32 points and two noise bins."""
    from env3d_torch.segmentation import rings as rk
    from env3d_torch.segmentation.describe import _noise_scatter_kernel, _plane_noise_scatters_kernel

    if not rk.available():
        pytest.skip("numba not importable")
    g = torch.Generator().manual_seed(3)
    st = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    X = (torch.rand(3, int(st[-1]), generator=g) + torch.tensor([[0.0], [0.0], [0.8]])).numpy()
    planes = np.array([k for k in range(len(sizes)) if sizes[k] > 0], np.int64)
    zk, nk = np.array([1.0, 1.6]), np.array([1.2, 0.9])
    sa, s0 = 1.425e-3, 2e-4
    S = _plane_noise_scatters_kernel(X, st, planes, zk, nk, sa, s0)
    subs = [np.arange(st[k], st[k + 1], max(1, (st[k + 1] - st[k]) // 4096)) for k in planes]
    sub = np.concatenate(subs)
    Xs = X[:, sub].astype(np.float64)
    zs = np.maximum(Xs[2], 1e-6)
    sg = rk._noise_kernel(zs, zk, nk, sa, s0, zs.size > 4096)
    offs = np.concatenate([[0], np.cumsum([q.size for q in subs])]).astype(np.int64)
    assert np.array_equal(S, _noise_scatter_kernel(Xs, sg / zs, offs))


def test_describe_frame_compiled_and_tensor_paths_agree():
    """A noisy two-plane frame with a noise model: the compiled moments (no gradients) and the
    tensor path (points with gradients) give the same planes and centroids to float rounding."""
    from env3d_torch.segmentation.cells import NoiseModel

    g = torch.Generator().manual_seed(8)
    P1, _ = _plane_points([0.2, -0.1, -1.0], 1.2)
    P2, _ = _plane_points([0.0, 0.3, -1.0], 2.5)
    P = torch.where(torch.arange(W)[None, None] < 70, P1, P2)
    P = P * (1 + 2e-3 * torch.randn(1, H, W, generator=g, dtype=torch.float64))
    L = torch.where(torch.arange(W)[None] < 70, 0, 1).expand(H, W).clone()
    fs = _frameseg(L, [0, 0])
    fs.noise = NoiseModel(torch.tensor([1.0], dtype=torch.float64), torch.tensor([1.0], dtype=torch.float64), 1.425e-3, 2e-4)
    a = describe_frame(fs, P, _K(), hulls=True, k_fit=2.5)
    b = describe_frame(fs, P.clone().requires_grad_(True), _K(), hulls=True, k_fit=2.5)
    assert len(a) == len(b) == 2
    for sa, sb in zip(a, b):
        assert torch.allclose(sa.centroid, sb.centroid.detach(), atol=1e-12)
        assert torch.allclose(sa.params["normal"], sb.params["normal"].detach(), atol=1e-9)
        assert float(sa.params["d"]) == pytest.approx(float(sb.params["d"].detach()), abs=1e-9)
        assert torch.allclose(sa.hull, sb.hull.detach(), atol=1e-9)


def test_offset_polygon_returns_clippers_vertices_as_float64_pixels():
    """The result is Clipper's own offset polygon (on the 1/64 px grid), ``(M,2)`` float64 pixels,
    also when the offset leaves several pieces (the largest is returned)."""
    import pyclipper

    rng = np.random.default_rng(4)
    t = np.sort(rng.uniform(0, 2 * np.pi, 40))
    blob = np.stack([60 + 25 * np.cos(t) * (1 + 0.3 * np.sin(5 * t)), 50 + 20 * np.sin(t)], 1).astype(np.int32)
    # two squares joined by a 1-px neck: shrinking by 1 px leaves two pieces
    dumbbell = np.array([[0, 0], [10, 0], [10, 4], [14, 4], [14, 0], [30, 0], [30, 16], [14, 16], [14, 5],
                         [10, 5], [10, 10], [0, 10]], np.int32)
    for poly, delta in ((blob, 0.25), (blob, -0.25), (dumbbell, -1.0)):
        co = pyclipper.PyclipperOffset(2.0, 0.25 * 64)
        co.AddPath((poly.astype(np.int64) * 64).tolist(), pyclipper.JT_MITER, pyclipper.ET_CLOSEDPOLYGON)
        ref = co.Execute(delta * 64)
        want = max(ref, key=lambda q: abs(pyclipper.Area(q)))
        got = offset_polygon(poly, delta)
        assert got.dtype == np.float64 and got.shape == (len(want), 2)
        assert np.array_equal(got, np.asarray(want, np.float64) / 64)
    assert len(ref) == 2  # the dumbbell case did split
