"""Layer split of plane segments (env3d_torch/segmentation/layers.py, ``layers=``)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from env3d_torch import unproject
from env3d_torch.segmentation import segment
from env3d_torch.segmentation import layers as ly
from env3d_torch.segmentation.grg import PLANE, GRGParams, _Models, plane_from_moments
from env3d_torch.segmentation.classify import _bin_moments
from test_segmentation import _angle, _best, _cast, _frames

SIG_A, SIG_0 = 1.425e-3, 2e-4  # the default Kinect noise model
needs_numba = pytest.mark.skipif(not ly._rk.available(), reason="numba is not available")


def _kinect(z: np.ndarray, seed: int) -> np.ndarray:
    sig = SIG_A * z ** 2 + SIG_0
    return np.where(z > 0, z + np.random.default_rng(seed).normal(0, 1, z.shape) * sig, 0).astype(np.float32)


def door_scene(step=0.03, z0=2.3, H=240, W=320, f=262.0, seed=0):
    """A door (0.9 x 1.2 m) ``step`` before a wall at ``z0``, both facing the camera, Kinect noise."""
    inside = lambda x: (np.abs(x[..., 0]) < 0.45) & (np.abs(x[..., 1]) < 0.6)  # noqa: E731
    z, K, lab = _cast(H, W, f, planes=[((0, 0, -1.0), z0 - step, inside, 1), ((0, 0, -1.0), z0, None, 0)])
    return _kinect(z, seed), K, lab


def _one_segment(z: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None):
    """Inputs of :func:`split_layers` with every valid pixel (or ``mask``) in plane segment 0."""
    fr = _frames(z, K)
    P = unproject(fr)[0].to(torch.float64)
    m = torch.from_numpy(z > 0) if mask is None else torch.from_numpy(mask & (z > 0))
    L = torch.where(m, 0, -1).to(torch.int64)
    sel = torch.nonzero(m.reshape(-1)).squeeze(1)
    m0, m1, m2 = _bin_moments(torch.zeros(sel.numel(), dtype=torch.long), P.reshape(3, -1)[:, sel].contiguous(), 1)
    n, d, mu, lam = plane_from_moments(m0, m1, m2)
    models = _Models(torch.device("cpu"))
    models.add(PLANE, n[0], d[0], mu[0], 0.0, m0[0], m1[0], m2[0], s=lam[0, 0].sqrt())
    sig = torch.from_numpy(SIG_A * z.astype(np.float64) ** 2 + SIG_0)
    return L, P, models, sig


def test_a_door_a_step_before_a_wall_becomes_two_planes():
    z, K, lab = door_scene(step=0.03)  # 3 cm at 2.3 m: 3.9 pixel noise widths
    off = segment(_frames(z, K), layers=False)[0]
    assert _best(off.labels, lab == 0)[0] == _best(off.labels, lab == 1)[0]  # the other stages join them
    res = segment(_frames(z, K))[0]
    ids = []
    for k, d_true in ((0, 2.3), (1, 2.27)):
        sid, cover, purity = _best(res.labels, lab == k)
        assert cover > 0.97 and purity > 0.97, (k, cover, purity)
        sg = res.by_id(sid)
        assert int(sg.cls) == 0
        assert abs(float(sg.params["d"]) - d_true) < 3e-3
        assert _angle(sg.params["normal"].numpy(), (0, 0, 1)) < 1.0
        ids.append(sid)
    assert ids[0] != ids[1]


def test_a_step_below_k_step_noise_widths_stays_one_plane():
    # 1 cm and 1.5 cm at 2.3 m (1.3 and 1.9 noise widths, below the final merge's k_step = 2.5) stay
    # one face, although the two sides are clearly separated in the smoothed field (the effect-size rule)
    for step in (0.01, 0.015):
        z, K, lab = door_scene(step=step)
        log = []
        L, P, models, sig = _one_segment(z, K)
        out = ly.split_layers(L, P, models, sig, GRGParams(), log=log)
        assert torch.equal(out, L) and len(models) == 1
        D, dl, scale, acc = log[0][0, :4].tolist()
        assert acc == 0 and dl < GRGParams().k_step * scale
        assert abs(dl - step) < 0.2 * step  # the step is measured
        assert D > GRGParams().layer_sep
    # with a smaller k_step the 1.5 cm step is split (the rule, not the separation, kept it)
    out = ly.split_layers(L, P, models, sig, GRGParams(k_step=1.5))
    assert len(models) == 2 and int((out == 1).sum()) > 0.9 * int((lab == 1).sum())


def test_one_noisy_plane_has_the_gaussian_separation_and_is_not_split():
    z, K, _ = door_scene(step=0.0)
    for seed in range(3):
        L, P, models, sig = _one_segment(_kinect(np.where(z > 0, 2.3, 0.0), seed), K)
        log = []
        out = ly.split_layers(L, P, models, sig, GRGParams(), log=log)
        assert torch.equal(out, L)
        D = float(log[0][0, 0])
        assert 2.3 < D < 3.0, D  # Otsu's split of a normal distribution: 2 * 0.798 / 0.603 = 2.65


def test_a_bent_surface_is_not_split():
    # a wall bowed towards the camera by 2.5 cm (3 noise widths) in the middle: one smooth surface,
    # the halves are no layers
    H, W, f = 240, 320, 262.0
    u = (np.arange(W) - W / 2) / (W / 2)
    z_true = np.broadcast_to(2.3 - 0.025 * (1 - u ** 2), (H, W)).astype(np.float64)
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], np.float32)
    for seed in range(2):
        L, P, models, sig = _one_segment(_kinect(z_true, seed), K)
        log = []
        out = ly.split_layers(L, P, models, sig, GRGParams(), log=log)
        assert torch.equal(out, L)
        assert float(log[0][0, 0]) < GRGParams().layer_sep


def _both_forms(L, P, sig, models, parallel=True):
    """The torch form's and the compiled pass's decisions on every segment of ``models``:
    ``(out_t, st_t, out_c, st_c)``."""
    H, W = L.shape
    R = len(models)
    prm = GRGParams()
    elig = torch.ones(R, dtype=torch.bool)
    args = (L, P, sig, elig, models.n, models.d, 38, ly._ITERS, prm.layer_sep, prm.k_step,
            prm.layer_radius, ly._SUB, ly._NBINS, ly._PRE, ly._MAX_SAMPLES)
    out_t, st_t = ly._decide_torch(*args, parallel)
    out_c, st_c = np.zeros(H * W, np.bool_), np.zeros((R, 5))
    ly._decide_kernel(L.numpy(), P.numpy(), sig.numpy(), elig.numpy(), models.n.numpy(), models.d.numpy(), *args[6:],
                      parallel, out_c, st_c)
    return out_t, st_t, out_c, st_c


@needs_numba
def test_compiled_and_torch_decisions_agree():
    z, K, lab = door_scene(step=0.03, seed=1)
    L, P, models, sig = _one_segment(z, K)
    H, W = L.shape
    out_t, st_t, out_c, st_c = _both_forms(L, P, sig, models)
    assert st_c[0, 3] == 1.0 and float(st_t[0, 3]) == 1.0
    np.testing.assert_allclose(st_t.numpy(), st_c, rtol=1e-6)
    assert (out_t.numpy() == out_c).mean() > 0.9999
    # the door side is the far side's pixels
    assert (out_c.reshape(H, W) == (lab == 1)).mean() > 0.99


@needs_numba
def test_compiled_and_torch_decisions_agree_on_several_segments():
    z, K, lab = door_scene(step=0.04, seed=2)
    L, P, models, sig = _one_segment(z, K)
    H, W = L.shape
    L = L.clone()
    L[:, W // 2:] = 1  # two segments holding half the door each ...
    L[: H // 5] = 2  # ... and a strip of wall only
    L[(torch.from_numpy(z) == 0)] = -1
    for k in (1, 2):
        m = (L == k).reshape(-1)
        p = P.reshape(3, -1)[:, m]
        m0, m1, m2 = _bin_moments(torch.zeros(p.shape[1], dtype=torch.long), p.contiguous(), 1)
        n, d, mu, lam = plane_from_moments(m0, m1, m2)
        models.add(PLANE, n[0], d[0], mu[0], 0.0, m0[0], m1[0], m2[0], s=lam[0, 0].sqrt())
    out_t, st_t, out_c, st_c = _both_forms(L, P, sig, models)
    assert st_c[:, 3].tolist() == [1.0, 1.0, 0.0], st_c  # the halves split, the wall strip does not
    np.testing.assert_allclose(st_t.numpy(), st_c, rtol=1e-6, atol=1e-12)
    assert (out_t.numpy() == out_c).mean() > 0.9999


def test_same_label_box_mean_against_a_direct_loop():
    g = torch.Generator().manual_seed(0)
    L = torch.randint(-1, 3, (9, 11), generator=g)
    L[2:7, 3:9] = 1
    P = torch.randn(3, 9, 11, generator=g, dtype=torch.float64)
    elig = torch.tensor([True, True, False])
    ref = torch.zeros(3, 9, 11, dtype=torch.float64)
    for i in range(9):
        for j in range(11):
            lab = int(L[i, j])
            if lab < 0 or not bool(elig[lab]):
                continue
            w = L[max(i - 2, 0): i + 3, max(j - 2, 0): j + 3] == lab
            ref[:, i, j] = P[:, max(i - 2, 0): i + 3, max(j - 2, 0): j + 3][:, w].mean(1)
    torch.testing.assert_close(ly.same_label_box_mean(L, P, elig, 2), ref)
    if ly._rk.available():  # the torch form too (other devices)
        rk = ly._rk
        try:
            ly._rk = type("NoNumba", (), {"available": staticmethod(lambda: False)})
            torch.testing.assert_close(ly.same_label_box_mean(L, P, elig, 2), ref)
        finally:
            ly._rk = rk


def test_kitchen_far_doors_become_segments_of_their_own():
    from env3d_torch.data.synthetic import make_preset, render, structured_light_noise

    r = render(make_preset("kitchen", "far", seed=0), H=480, W=640)
    depth = structured_light_noise(r.depth, torch.Generator().manual_seed(0), normals=r.normals, points=r.points)
    fr = r.frames(depth=depth)
    inst = r.instance[0].numpy()
    doors = [i for i, e in r.instances[0].items() if e["n_pixels"] > 15000 and abs(float(e["params"]["normal"][2])) > 0.9
             and np.ptp(np.nonzero(inst == i)[1]) < 200]  # the door fronts (the carcass front spans the counter)
    assert len(doors) == 4

    def separate(res):
        return sum(min(c, p) > 0.9 for c, p in (_best(res.labels, inst == i)[1:] for i in doors))

    assert separate(segment(fr, layers=False)[0]) == 0  # the doors and the carcass are one plane
    assert separate(segment(fr)[0]) == 4


def test_batch_equals_frames_one_by_one():
    zs, Ks = [], []
    for seed in range(2):
        z, K, _ = door_scene(step=0.03, seed=seed)
        zs.append(z)
        Ks.append(K)
    from env3d_torch import Frames

    fr = Frames.from_depth(torch.from_numpy(np.stack(zs)), torch.from_numpy(np.stack(Ks)))
    both = segment(fr)
    for b in range(2):
        one = segment(_frames(zs[b], Ks[b]))[0]
        assert torch.equal(both[b].labels, one.labels)
        assert len(both[b].segments) == len(one.segments) == 2


@pytest.mark.parametrize("kw, err", [({"layer_sep": 0.0}, ValueError), ({"layer_radius": 0}, ValueError),
                                      ({"layer_radius": 1.5}, TypeError), ({"layers": "yes"}, TypeError)])
def test_bad_layer_arguments(kw, err):
    z, K, _ = door_scene()
    with pytest.raises(err, match=next(iter(kw))):
        segment(_frames(z, K), **kw)


def test_real_kinect_frames_split_little():
    """TUM fr1_rpy (real Kinect, an office desk): the layer split only takes small pieces off a few
    segments (no large real face is split; skips without the data)."""
    from PIL import Image

    from env3d_torch import Frames, data_root

    root = data_root() / "tum_fr1_rpy"
    if not (root / "depth.txt").exists():
        pytest.skip(f"data missing: {root / 'depth.txt'}")
    lines = [ln.split() for ln in (root / "depth.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    K = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]], np.float32)
    for i in (0, 150, 420):  # 150 and 420 hold splits (scripts/diag_layers.py)
        fr = Frames.from_depth((np.asarray(Image.open(root / lines[i][1]), np.float32) / 5000.0)[None], K[None])
        a = segment(fr, layers=False)[0].labels.numpy()
        b = segment(fr)[0].labels.numpy()
        assert ((a >= 0) == (b >= 0)).all()  # no pixel gains or loses a segment
        new = 0  # pixels of the segments split off: every segment of b but the largest from one of a
        for s in np.unique(a[a >= 0]):
            sizes = np.unique(b[a == s], return_counts=True)[1]
            new += int(sizes.sum() - sizes.max())
        assert new <= 0.02 * int((b >= 0).sum()), (i, new)
        assert len(np.unique(b[b >= 0])) - len(np.unique(a[a >= 0])) <= 3


def test_split_layers_and_box_mean_bad_input():
    z, K, _ = door_scene()
    L, P, models, sig = _one_segment(z, K)
    with pytest.raises(TypeError, match="L must be an int64"):
        ly.split_layers(L.int(), P, models, sig, GRGParams())
    with pytest.raises(ValueError, match="P must have shape"):
        ly.split_layers(L, P[:2], models, sig, GRGParams())
    with pytest.raises(ValueError, match="sig must have shape"):
        ly.split_layers(L, P, models, sig[:-1], GRGParams())
    with pytest.raises(ValueError, match="models has 1 rows"):
        ly.split_layers(L + 1, P, models, sig, GRGParams())
    with pytest.raises(TypeError, match="elig must be a bool"):
        ly.same_label_box_mean(L, P, torch.ones(1), 2)
    with pytest.raises(ValueError, match="elig has 1 entries"):
        ly.same_label_box_mean(L + 1, P, torch.ones(1, dtype=torch.bool), 2)
    # no plane segment large enough: the labels come back unchanged
    small = torch.full_like(L, -1)
    small[:10, :10] = 0
    assert torch.equal(ly.split_layers(small, P, models, sig, GRGParams()), small)


def apron_leg_scene(step=0.025, z0=1.85, seed=0, H=480, W=640, f=525.0):
    """A table's front: an apron (1.24 x 0.04 m) facing the camera at ``z0`` and a leg (0.05 x
    0.7 m) ``step`` behind it below its left end, Kinect noise. Labels: 1 apron, 2 leg."""
    apron = lambda x: (np.abs(x[..., 0]) < 0.62) & (np.abs(x[..., 1]) < 0.02)  # noqa: E731
    leg = lambda x: (x[..., 0] > -0.6) & (x[..., 0] < -0.55) & (x[..., 1] >= 0.02) & (x[..., 1] < 0.72)  # noqa: E731
    z, K, lab = _cast(H, W, f, planes=[((0, 0, -1.0), z0, apron, 1), ((0, 0, -1.0), z0 + step, leg, 2)])
    return _kinect(z, seed), K, lab


@pytest.mark.parametrize("parallel", [True, False])
def test_a_thin_leg_below_its_apron_needs_the_parallel_candidate(monkeypatch, parallel):
    # two thin strips at right angles: each strip's own plane is free to tilt about its long axis,
    # so the free two-plane split mixes the leg's upper half with the apron; the parallel
    # candidate (common normal from the strips' tangents, parallel planes) separates them
    monkeypatch.setattr(ly, "_PARALLEL", parallel)
    z, K, lab = apron_leg_scene()
    L, P, models, sig = _one_segment(z, K, mask=lab > 0)
    log = []
    out = ly.split_layers(L, P, models, sig, GRGParams(), log=log)
    v = out[torch.from_numpy(lab > 0)]
    if not parallel:
        assert torch.equal(out, L) and float(log[0][0, 3]) == 0.0
        return
    assert float(log[0][0, 3]) == 1.0 and float(log[0][0, 0]) >= GRGParams().layer_sep
    ids = torch.unique(v)
    assert ids.numel() == 2
    a, b = (torch.mode(out[torch.from_numpy(lab == k)]).values for k in (1, 2))
    assert a != b
    agree = ((out == a) & torch.from_numpy(lab == 1)).sum() + ((out == b) & torch.from_numpy(lab == 2)).sum()
    assert float(agree) / int((lab > 0).sum()) > 0.97
    # the step the decision measured: the faces' 2.5 cm (the sides' parallel planes)
    assert abs(float(log[0][0, 1]) - 0.025) < 0.004


@needs_numba
def test_compiled_and_torch_parallel_candidates_agree():
    z, K, lab = apron_leg_scene(seed=3)
    L, P, models, sig = _one_segment(z, K, mask=lab > 0)
    out_t, st_t, out_c, st_c = _both_forms(L, P, sig, models)
    assert st_c[0, 3] == 1.0 and float(st_t[0, 3]) == 1.0
    np.testing.assert_allclose(st_t.numpy(), st_c, rtol=1e-6)
    assert (out_t.numpy() == out_c).mean() > 0.9999
    # without the candidate neither splits
    out_t, st_t, out_c, st_c = _both_forms(L, P, sig, models, parallel=False)
    assert float(st_t[0, 3]) == 0.0 and st_c[0, 3] == 0.0 and not bool(out_t.any()) and not out_c.any()


@needs_numba
def test_moving_a_point_between_moment_sums_equals_summing_anew():
    """``rings._move_point`` (the two-plane refinement's update of the sides' moments by the samples
    that change sides) gives the sums of a fresh accumulation of the new split."""
    rng = np.random.default_rng(3)
    P = rng.normal(2.0, 0.5, (3, 200))
    side = rng.random(200) < 0.4
    new = side.copy()
    new[rng.choice(200, 37, replace=False)] ^= True
    m0, m1, m2 = np.zeros(2), np.zeros((2, 3)), np.zeros((2, 3, 3))
    for t in range(200):
        ly._rk._add_point(m0, m1, m2, int(side[t]), *P[:, t])
    for t in np.nonzero(new != side)[0]:
        ly._rk._move_point(m0, m1, m2, int(side[t]), int(new[t]), *P[:, t])
    f0, f1, f2 = np.zeros(2), np.zeros((2, 3)), np.zeros((2, 3, 3))
    for t in range(200):
        ly._rk._add_point(f0, f1, f2, int(new[t]), *P[:, t])
    np.testing.assert_array_equal(m0, f0)
    np.testing.assert_allclose(m1, f1, rtol=1e-13)
    np.testing.assert_allclose(m2, f2, rtol=1e-13)


@needs_numba
@pytest.mark.parametrize("step", [1, 2, 3])
def test_window_means_along_a_row_equal_the_direct_windows(step):
    """``_window_mean_row`` (column sums kept along a row, the decisions' samples every ``step``-th
    pixel, labels changing within the windows) gives the direct same-label window means."""
    rng = np.random.default_rng(step)
    L = rng.integers(-1, 3, (13, 17)).astype(np.int64)
    L[3:10, 4:14] = 1
    P = rng.normal(2.0, 0.5, (3, 13, 17)).astype(np.float32)
    H, W = L.shape
    cs, tag = np.empty((W, 4)), np.empty(W, np.int64)
    q, ref = np.empty(3), np.empty(3)
    n = 0
    for i in range(0, H, step):
        tag[:] = -2
        for j in range(0, W, step):
            if L[i, j] < 0:
                continue
            ly._window_mean_row(L, P, L[i, j], i, j, 2, H, W, cs, tag, q)
            ly._window_mean(L, P, L[i, j], i, j, 2, H, W, ref)
            np.testing.assert_allclose(q, ref, rtol=1e-12)
            n += 1
    assert n > 20
