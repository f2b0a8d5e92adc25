"""Tests of env3d_torch.primitives: closed forms, robust refinement, degeneracy, gradients."""
from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch

from env3d_torch import Frames, Segment, SegmentationResult, SurfaceClass
from env3d_torch.primitives import (
    cylinder_residuals, fit_circle, fit_cylinder, fit_plane, plane_residuals, refine_primitives,
)
from env3d_torch.primitives.scenes import (
    closed_form_segmentation, kinect_K, random_scene, render_primitives, structured_light_noise,
)


def _ang(a, b) -> float:
    a = torch.as_tensor(a, dtype=torch.float64).detach()
    b = torch.as_tensor(b, dtype=torch.float64).detach()
    return math.acos(min(1.0, abs(float(a @ b)) / float(a.norm() * b.norm())))


def _scene(seed, H=120, W=160, noise=1.5, dtype=torch.float32):
    rng = np.random.default_rng(seed)
    prims = random_scene(rng, H, W)
    K = kinect_K(H, W)
    z, lab = render_primitives(K, H, W, prims)
    if noise:
        z = structured_light_noise(z, noise, torch.Generator().manual_seed(seed))
    fr = Frames.from_depth(z.to(dtype)[None], K.to(dtype)[None])
    return fr, lab, prims


def _single_cylinder_frames(H=24, W=32, dtype=torch.float64, radius=0.05, z0=0.6, noise=0.0, seed=0):
    """A frame filled by a vertical cylinder in front of a wall."""
    K = kinect_K(H, W)
    prims = [
        {"cls": "plane", "normal": torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64), "d": 1.5},
        {"cls": "cylinder", "axis": torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64),
         "origin": torch.tensor([0.0, 1.0, z0], dtype=torch.float64), "radius": radius, "height": (0.0, 2.0)},
    ]
    z, lab = render_primitives(K, H, W, prims)
    if noise:
        z = structured_light_noise(z, noise, torch.Generator().manual_seed(seed), quant=0)
    return z.to(dtype), K.to(dtype), lab, prims


def _perturbed_seg(lab, prims, dtype=torch.float64, da=0.05, dr=0.01, dn=0.05):
    """Segmentation records with GT params perturbed (axis/normal tilted, radius and origin off)."""
    segs = []
    for k, p in enumerate(prims):
        if p["cls"] == "plane":
            n = p["normal"] + torch.tensor([dn, -dn, 0.0], dtype=torch.float64)
            n = n / n.norm()
            params = {"normal": n.to(dtype), "d": torch.tensor(p["d"] + 0.01, dtype=dtype)}
            cls = SurfaceClass.PLANE
        else:
            a = p["axis"] + torch.tensor([da, 0.0, da], dtype=torch.float64)
            a = a / a.norm()
            params = {"axis": a.to(dtype), "origin": (p["origin"] + torch.tensor([0.005, 0.0, -0.005], dtype=torch.float64)).to(dtype),
                      "radius": torch.tensor(p["radius"] - dr, dtype=dtype), "height": torch.tensor([0.0, 1.0], dtype=dtype)}
            cls = SurfaceClass.CYLINDER
        segs.append(Segment(id=k, cls=cls, n_pixels=int((lab == k).sum()), centroid=torch.zeros(3, dtype=dtype), params=params))
    return SegmentationResult(labels=lab.clone(), segments=segs)


# ----------------------------------------------------------------------------- closed forms
def test_fit_plane_exact_and_oriented():
    g = torch.Generator().manual_seed(0)
    n = torch.tensor([0.2, -0.5, -0.8], dtype=torch.float64)
    n = n / n.norm()
    d = 1.3
    uv = torch.rand(2, 50, 2, generator=g, dtype=torch.float64)
    b1 = torch.linalg.cross(n, torch.tensor([1.0, 0, 0], dtype=torch.float64))
    b1 = b1 / b1.norm()
    b2 = torch.linalg.cross(n, b1)
    pts = -d * n + uv[..., :1] * b1 + uv[..., 1:] * b2
    mask = torch.ones(2, 50, dtype=torch.bool)
    mask[1, 40:] = False
    pts[1, 40:] = 99.0  # padding must be ignored
    nn, dd, ev = fit_plane(pts, mask=mask)
    assert nn.shape == (2, 3) and dd.shape == (2,) and ev.shape == (2, 3)
    for i in range(2):
        assert torch.allclose(nn[i], n, atol=1e-9) and abs(float(dd[i]) - d) < 1e-9
    assert (plane_residuals(pts[:1], nn[:1], dd[:1]).abs() < 1e-9).all()


def test_fit_circle_and_cylinder_exact():
    th = torch.linspace(0.3, 2.0, 40, dtype=torch.float64)
    xy = torch.stack([0.1 + 0.07 * torch.cos(th), -0.2 + 0.07 * torch.sin(th)], -1)
    c, r = fit_circle(xy[None])
    assert torch.allclose(c[0], torch.tensor([0.1, -0.2], dtype=torch.float64), atol=1e-9)
    assert abs(float(r[0]) - 0.07) < 1e-9
    a = torch.tensor([0.1, -1.0, 0.2], dtype=torch.float64)
    a = a / a.norm()
    o = torch.tensor([0.05, 0.4, 1.2], dtype=torch.float64)
    z, K, lab, prims = _single_cylinder_frames()
    pts = Frames.from_depth(z[None], K[None])
    from env3d_torch import unproject
    P = unproject(pts)[0].permute(1, 2, 0)[lab == 1][None]
    f = fit_cylinder(P, axis=prims[1]["axis"][None])
    assert abs(float(f["radius"][0]) - 0.05) < 1e-8
    assert float(cylinder_residuals(P, f["axis"], f["origin"], f["radius"]).abs().max()) < 1e-8
    del a, o


# ----------------------------------------------------------------------------- refinement accuracy
def test_refine_noise_free_recovers_ground_truth():
    z, K, lab, prims = _single_cylinder_frames(H=48, W=64)
    fr = Frames.from_depth(z[None], K[None])
    seg = _perturbed_seg(lab, prims)
    ref = refine_primitives(fr, [seg], iterations=15)[0]
    s_p, s_c = ref.segments
    assert not s_c.extra["degenerate"] and not s_p.extra["degenerate"]
    assert abs(float(s_c.params["radius"]) - 0.05) < 1e-6
    assert _ang(s_c.params["axis"], prims[1]["axis"]) < 1e-6
    # origin on the true axis
    o = s_c.params["origin"].detach()
    q = o - prims[1]["origin"]
    assert float((q - (q @ prims[1]["axis"]) * prims[1]["axis"]).norm()) < 1e-6
    assert _ang(s_p.params["normal"], prims[0]["normal"]) < 1e-7
    assert abs(float(s_p.params["d"]) - 1.5) < 1e-6
    assert s_c.extra["rms"] < 1e-6 and s_c.extra["converged"]
    h = s_c.params["height"]
    assert h.shape == (2,) and float(h[0]) < float(h[1])
    assert float(s_p.params["normal"] @ torch.tensor([0.0, 0.0, 1.5], dtype=torch.float64)) < 0  # towards camera


@functools.lru_cache(maxsize=None)
def _noisy_case(seed):
    fr, lab, prims = _scene(seed)
    return fr, prims, closed_form_segmentation(fr, lab[None], [[p["cls"] for p in prims]])


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_refine_beats_closed_form_on_noisy_scenes(loss):
    errs = {k: [] for k in ("pn0", "pn1", "r0", "r1", "a0", "a1")}
    for seed in range(3):
        fr, prims, seg = _noisy_case(seed)
        ref = refine_primitives(fr, seg, iterations=10, loss=loss)
        for s0, s1 in zip(seg[0].segments, ref[0].segments):
            p = prims[s0.id]
            assert s1.id == s0.id and s1.cls == s0.cls
            if p["cls"] == "plane":
                errs["pn0"].append(_ang(s0.params["normal"], p["normal"]))
                errs["pn1"].append(_ang(s1.params["normal"], p["normal"]))
            else:
                errs["r0"].append(abs(float(s0.params["radius"]) - p["radius"]))
                errs["r1"].append(abs(float(s1.params["radius"]) - p["radius"]))
                errs["a0"].append(_ang(s0.params["axis"], p["axis"]))
                errs["a1"].append(_ang(s1.params["axis"], p["axis"]))
    m = {k: float(np.mean(v)) for k, v in errs.items()}
    assert len(errs["r0"]) >= 3
    assert m["pn1"] < 0.7 * m["pn0"]
    assert m["r1"] < 0.7 * m["r0"]
    assert m["a1"] < 0.7 * m["a0"]


def test_refine_robust_to_outliers():
    """Flying pixels (depths mixed between cylinder and wall) labelled as cylinder, as a real sensor
    gives at silhouettes: the robust losses keep the radius, least squares does not."""
    z, K, lab, prims = _single_cylinder_frames(H=48, W=64, noise=1.0, z0=0.8)
    g = torch.Generator().manual_seed(3)
    cols = torch.nonzero((lab == 1).any(0)).squeeze(1)
    lab2, z2 = lab.clone(), z.clone()
    for c in (int(cols.min()) - 1, int(cols.max()) + 1):  # one column of mixed pixels on each side
        alpha = torch.rand(z.shape[0], generator=g, dtype=z.dtype)
        z2[:, c] = alpha * 0.8 + (1 - alpha) * z[:, c]
        lab2[:, c] = 1
    fr = Frames.from_depth(z2[None], K[None])
    seg = _perturbed_seg(lab2, prims, da=0.02, dr=0.005)
    r = {l: float(refine_primitives(fr, [seg], loss=l)[0].segments[1].params["radius"]) for l in ("l2", "cauchy")}
    # (Huber, being monotone, is not meant for 25 % gross outliers from a poor start)
    assert abs(r["cauchy"] - 0.05) < 0.1 * abs(r["l2"] - 0.05)
    assert abs(r["cauchy"] - 0.05) < 1e-2


# ----------------------------------------------------------------------------- degenerate / empty / bad input
def test_degenerate_flags_keep_input_params():
    z, K, lab, prims = _single_cylinder_frames(H=48, W=64)
    fr = Frames.from_depth(z[None], K[None])
    lab2 = torch.full_like(lab, -1)
    lab2[10, 0:15] = 0  # one image row of the wall: collinear points
    assert (lab[10, 0:15] == 0).all()
    cols = torch.nonzero((lab == 1).any(0)).squeeze(1)
    c0 = int(cols.float().mean())
    lab2[:, c0:c0 + 2] = 1  # a two-pixel strip of the cylinder: tiny arc (~0.2 rad)
    lab2[0, 0:3] = 2  # three pixels of wall: too few points
    segs = _perturbed_seg(lab2, prims).segments
    segs.append(Segment(id=2, cls=SurfaceClass.PLANE, n_pixels=3, centroid=torch.zeros(3, dtype=torch.float64),
                        params={"normal": torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64), "d": torch.tensor(1.5, dtype=torch.float64)}))
    segs.append(Segment(id=7, cls=SurfaceClass.OTHER, n_pixels=0, centroid=torch.zeros(3), params={}))
    seg = SegmentationResult(labels=lab2, segments=segs)
    ref = refine_primitives(fr, [seg])[0]
    for s0, s1 in zip(seg.segments[:3], ref.segments[:3]):
        assert s1.extra["degenerate"], s1.id
        assert not s1.extra["converged"]
        assert s1.extra["rms"] == -1.0
        for k, v in s0.params.items():
            assert torch.equal(torch.as_tensor(s1.params[k]), torch.as_tensor(v))
        assert math.isfinite(s1.extra["rms"])
    assert ref.segments[1].extra["arc"] < 0.35
    assert ref.segments[3].params == {} and "degenerate" not in ref.segments[3].extra


def test_nan_input_params_and_all_invalid_frames():
    z, K, lab, prims = _single_cylinder_frames()
    seg = _perturbed_seg(lab, prims)
    seg.segments[1].params["radius"] = torch.tensor(float("nan"), dtype=torch.float64)
    ref = refine_primitives(Frames.from_depth(z[None], K[None]), [seg])[0]
    assert ref.segments[1].extra["degenerate"] and not ref.segments[0].extra["degenerate"]
    # all-invalid depth: every segment degenerate, nothing NaN, nothing raised
    fr0 = Frames.from_depth(torch.zeros_like(z)[None], K[None])
    ref0 = refine_primitives(fr0, [_perturbed_seg(lab, prims)])[0]
    assert all(s.extra["degenerate"] for s in ref0.segments)
    for s in ref0.segments:
        for v in s.params.values():
            assert torch.isfinite(torch.as_tensor(v)).all()
    # no segments at all
    out = refine_primitives(fr0, [SegmentationResult(labels=torch.full_like(lab, -1), segments=[])])
    assert len(out) == 1 and out[0].segments == []


def test_bad_inputs_raise_naming_argument():
    z, K, lab, prims = _single_cylinder_frames()
    fr = Frames.from_depth(z[None], K[None])
    seg = _perturbed_seg(lab, prims)
    with pytest.raises(TypeError, match="frames"):
        refine_primitives(z, [seg])
    with pytest.raises(TypeError, match="segmentation"):
        refine_primitives(fr, [1])
    with pytest.raises(ValueError, match="segmentation"):
        refine_primitives(fr, [seg, seg])
    with pytest.raises(ValueError, match="mode"):
        refine_primitives(fr, [seg], mode="magic")
    with pytest.raises(ValueError, match="loss"):
        refine_primitives(fr, [seg], loss="l7")
    with pytest.raises(ValueError, match="iterations"):
        refine_primitives(fr, [seg], iterations=-1)
    with pytest.raises(TypeError, match="iterations"):
        refine_primitives(fr, [seg], iterations=2.5)
    with pytest.raises(ValueError, match="scale"):
        refine_primitives(fr, [seg], scale=-1.0)
    bad = SegmentationResult(labels=lab[:-1], segments=seg.segments)
    with pytest.raises(ValueError, match="labels"):
        refine_primitives(fr, [bad])


# ----------------------------------------------------------------------------- batch, dtype, modes
def test_batch_equals_one_by_one_and_dtype():
    frs, segs = [], []
    for seed in (3, 4):
        fr, lab, prims = _scene(seed, H=60, W=80)
        frs.append(fr)
        segs += closed_form_segmentation(fr, lab[None], [[p["cls"] for p in prims]])
    batch = refine_primitives(Frames.cat(frs), segs, iterations=6)
    for b in range(2):
        single = refine_primitives(frs[b], [segs[b]], iterations=6)[0]
        for s_b, s_1 in zip(batch[b].segments, single.segments):
            for k in s_1.params:
                vb, v1 = torch.as_tensor(s_b.params[k]), torch.as_tensor(s_1.params[k])
                assert vb.dtype == torch.float32
                assert torch.allclose(vb, v1, atol=2e-5, rtol=1e-4), (b, s_1.id, k)
            assert s_b.extra["degenerate"] == s_1.extra["degenerate"]


def test_implicit_mode_matches_unrolled_values_and_gradients():
    z, K, lab, prims = _single_cylinder_frames(H=24, W=32, noise=1.0)
    seg = _perturbed_seg(lab, prims, da=0.02, dr=0.003)
    out = {}
    for mode in ("unrolled", "implicit"):
        zt = z.clone()[None].requires_grad_(True)
        ref = refine_primitives(Frames.from_depth(zt, K[None]), [seg], iterations=25, mode=mode, scale=1.425e-3)[0]
        r = ref.segments[1].params["radius"]
        (g,) = torch.autograd.grad(r, zt)
        out[mode] = (float(r.detach()), g)
    assert abs(out["unrolled"][0] - out["implicit"][0]) < 1e-9
    gu, gi = out["unrolled"][1], out["implicit"][1]
    assert torch.isfinite(gi).all() and gi.abs().sum() > 0
    assert float((gu - gi).norm() / gu.norm()) < 1e-3


def test_no_grad_works_and_returns_plain_tensors():
    fr, lab, prims = _scene(5, H=60, W=80)
    seg = closed_form_segmentation(fr, lab[None], [[p["cls"] for p in prims]])
    with torch.no_grad():
        ref = refine_primitives(fr, seg)
    for s in ref[0].segments:
        for v in s.params.values():
            assert not torch.as_tensor(v).requires_grad


# ----------------------------------------------------------------------------- gradients
@pytest.mark.parametrize("mode", ["unrolled", "implicit"])
def test_gradcheck_depth_to_primitives(mode):
    """Refined plane + cylinder parameters vs. depth: analytic gradient = finite differences."""
    z, K, lab, prims = _single_cylinder_frames(H=10, W=14, z0=0.35, noise=1.0, seed=1)
    seg = _perturbed_seg(lab, prims, da=0.02, dr=0.003, dn=0.02)
    assert (lab == 1).sum() >= 30 and (lab == 0).sum() >= 20

    def f(depth):
        # fixed robust scale: with the MAD scale the map is only piecewise smooth (median switches)
        ref = refine_primitives(Frames.from_depth(depth, K[None]), [seg], iterations=25 if mode == "implicit" else 5,
                                mode=mode, scale=1.425e-3, min_points=10)[0]
        sp, sc = ref.segments
        assert not sp.extra["degenerate"] and not sc.extra["degenerate"]
        return torch.cat([sp.params["normal"], sp.params["d"][None], sc.params["axis"], sc.params["origin"], sc.params["radius"][None]])

    zt = z.clone()[None].requires_grad_(True)
    assert torch.autograd.gradcheck(f, (zt,), eps=1e-7, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_radius_loss_backprops_to_depth_and_K():
    """The check's gradient test, on a scene that shows a cylinder: finite, non-zero gradients."""
    z, K, lab, prims = _single_cylinder_frames(H=30, W=40, noise=1.5)
    zt = z.clone()[None].requires_grad_(True)
    Kt = K.clone()[None].requires_grad_(True)
    ref = refine_primitives(Frames.from_depth(zt, Kt), [_perturbed_seg(lab, prims)], iterations=10)
    loss = sum(s.params["radius"].sum() for s in ref[0].segments if "cyl" in str(s.cls))
    loss.backward()
    for g in (zt.grad, Kt.grad):
        assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0


def test_config_keys_are_the_keyword_arguments():
    import inspect
    import pathlib

    import yaml

    cfg = yaml.safe_load((pathlib.Path(__file__).resolve().parents[1] / "configs/refine/default.yaml").read_text())
    sig = inspect.signature(refine_primitives).parameters
    kws = {k: v.default for k, v in sig.items() if k not in ("frames", "segmentation")}
    assert set(cfg) == set(kws)
    assert all(cfg[k] == kws[k] for k in kws)


def test_primitive_residuals_zero_on_truth_and_differentiable():
    from env3d_torch.primitives import primitive_residuals

    z, K, lab, prims = _single_cylinder_frames(H=24, W=32)
    zt = z.clone()[None].requires_grad_(True)
    fr = Frames.from_depth(zt, K[None])
    ref = refine_primitives(fr, [_perturbed_seg(lab, prims)], iterations=15)
    r, m, zz, rows = primitive_residuals(fr, ref)
    assert r.shape == m.shape == zz.shape and len(rows) == 2
    assert float(r.detach().abs().max()) < 1e-6
    (r ** 2).sum().backward()
    assert torch.isfinite(zt.grad).all()


def test_plane_fast_path_matches_generic_lm():
    """The inverse-depth IRLS fast path minimises the same ray-residual cost as the generic LM on
    (n, d): same optimum on noisy planes (float64, fixed scale, both run to convergence)."""
    from env3d_torch.primitives.refine import _plane_fns, _robust_lm, refine_planes

    g = torch.Generator().manual_seed(0)
    S, N = 3, 400
    n_true = torch.tensor([[0.0, 0.3, -0.95], [0.5, -0.2, -0.84], [0.0, -0.9, -0.44]], dtype=torch.float64)
    n_true = n_true / n_true.norm(dim=-1, keepdim=True)
    d_true = torch.tensor([2.0, 1.5, 1.0], dtype=torch.float64)
    q = torch.cat([torch.rand(S, N, 2, generator=g, dtype=torch.float64) - 0.5, torch.ones(S, N, 1, dtype=torch.float64)], -1)
    z = -d_true[:, None] / (q @ n_true[..., None])[..., 0]
    z = z + 1.425e-3 * z * z * torch.randn(S, N, generator=g, dtype=torch.float64)
    x = q * z[..., None]
    mask = torch.ones(S, N, dtype=torch.bool)
    mask[2, 300:] = False
    x[2, 300:] = 0.0
    n0 = n_true + 0.05 * torch.randn(S, 3, generator=g, dtype=torch.float64)
    n0 = n0 / n0.norm(dim=-1, keepdim=True)
    kw = dict(iterations=40, scale=1.425e-3, tol=1e-12)
    n_f, d_f, info = refine_planes(x, mask, n0, d_true + 0.02, **kw)
    c = (x * mask[..., None]).sum(1) / mask.sum(1, keepdim=True)
    resjac, retract = _plane_fns(c, 0.1)
    e0 = (n0 * c).sum(-1) + d_true + 0.02
    (n_g, e_g), _, _ = _robust_lm((n0, e0), resjac, retract, x, mask, torch.ones(S, dtype=torch.bool), loss="huber", loss_k=None,
                                  sigma_model="kinect", lr=1.0, damping=1e-3, recenter=None, detach_weights=False, **kw)
    n_g = n_g * torch.where((n_g * c).sum(-1, keepdim=True) > 0, -1.0, 1.0)
    # planes 0, 1: identical optimum; plane 2 is seen at grazing incidence at one edge (|cos| < cos_min,
    # clamped residuals), where the fast path's Jacobian is the unclamped one: optimum within 1e-4 rad
    assert torch.allclose(n_f[:2], n_g[:2], atol=1e-7)
    assert torch.allclose(d_f[:2], (e_g - (n_g * c).sum(-1))[:2], atol=1e-7)
    assert _ang(n_f[2], n_g[2]) < 1e-4
    assert all(_ang(n_f[i], n_true[i]) < 5e-3 for i in range(S))
    assert bool(info["converged"].all())


# ----------------------------------------------------------------------------- documented entry points
def test_entry_point_on_segment_output_keeps_records_and_graph():
    """``env3d_torch.refine_primitives(frames, segment(frames))``: the same records as ``segment``
    (ids, classes, sizes, labels), refined params, differentiable w.r.t. ``frames.depth``."""
    import env3d_torch

    fr, lab, prims = _scene(11, H=120, W=160)
    seg = env3d_torch.segment(fr)
    assert any(str(s.cls).lower().endswith(("plane", "cylinder")) for s in seg[0].segments)
    for mode in ("unrolled", "implicit"):
        zt = fr.depth.double().clone().requires_grad_(True)
        frg = Frames.from_depth(zt, fr.K.double())
        ref = env3d_torch.refine_primitives(frg, seg, iterations=10, mode=mode)
        assert len(ref) == 1 and len(ref[0].segments) == len(seg[0].segments)
        assert torch.equal(torch.as_tensor(ref[0].labels), torch.as_tensor(seg[0].labels))
        for s0, s1 in zip(seg[0].segments, ref[0].segments):
            assert (s0.id, str(s0.cls), s0.n_pixels) == (s1.id, str(s1.cls), s1.n_pixels)
            assert set(s0.params) <= set(s1.params)
            assert {"converged", "degenerate", "rms"} <= set(s1.extra) or SurfaceClass.parse(s1.cls) not in (SurfaceClass.PLANE, SurfaceClass.CYLINDER)
        refined = [v for s in ref[0].segments if not s.extra.get("degenerate", True) for v in s.params.values()
                   if torch.is_tensor(v) and v.requires_grad]
        assert refined, mode
        (g,) = torch.autograd.grad(sum(v.sum() for v in refined), zt)
        assert torch.isfinite(g).all() and g.abs().sum() > 0, mode


def test_pipeline_refine_stage_with_upstream_module_and_no_grad():
    """The per-frame pipeline with the refine stage takes an nn.Module upstream: a loss on the refined
    primitives reaches the module's parameter; under no_grad nothing keeps a graph."""
    from env3d_torch.pipeline import Pipeline

    fr, lab, prims = _scene(12, H=120, W=160)

    from _modules import DepthScale

    up = DepthScale()
    p = Pipeline(stages=["segmentation", "refine"], upstream=up, num_threads=1)
    out = p.process(fr)
    vals = [v for s in out[0].segmentation.segments if not s.extra.get("degenerate", True)
            for k, v in s.params.items() if k in ("d", "radius") and torch.is_tensor(v) and v.requires_grad]
    assert vals
    sum(v.sum() for v in vals).backward()
    assert up.s.grad is not None and torch.isfinite(up.s.grad) and up.s.grad.abs() > 0
    with torch.no_grad():
        out = Pipeline(stages=["segmentation", "refine"], upstream=up, num_threads=1).process(fr)
    assert all(not torch.as_tensor(v).requires_grad for s in out[0].segmentation.segments for v in s.params.values()
               if torch.is_tensor(v))


def test_angular_coverage_trim_masks_and_bad_input():
    from env3d_torch.primitives.cylinder import angular_coverage

    a = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    o = torch.zeros(3, dtype=torch.float64)
    t = torch.linspace(-1.0, 1.0, 101, dtype=torch.float64)  # an arc of 2 rad ...
    t = torch.cat([t, torch.tensor([2.5, -2.5], dtype=torch.float64)])  # ... and two stray points
    pts = torch.stack([torch.cos(t), torch.sin(t), torch.zeros_like(t)], 1)
    assert abs(float(angular_coverage(pts, a, o)) - 5.0) < 1e-9  # max - min sees the strays
    assert abs(float(angular_coverage(pts, 3.0 * a, o, trim=0.02)) - 2.0 * 0.96 * 103 / 102) < 0.05  # trimmed: the arc
    # batched with a mask = each set alone
    P = torch.stack([pts, pts.flip(0)])
    m = torch.ones(2, 103, dtype=torch.bool)
    m[1, :40] = False
    got = angular_coverage(P, a.expand(2, 3), o.expand(2, 3), m, trim=0.02)
    assert torch.allclose(got[0], angular_coverage(pts, a, o, trim=0.02))
    assert torch.allclose(got[1], angular_coverage(pts.flip(0)[40:], a, o, trim=0.02))
    assert float(angular_coverage(P, a.expand(2, 3), o.expand(2, 3), torch.zeros(2, 103, dtype=torch.bool), trim=0.02).abs().sum()) == 0.0
    # unmasked batch = one by one; no points: no arc
    assert torch.allclose(angular_coverage(P, a.expand(2, 3), o.expand(2, 3), trim=0.02),
                          torch.stack([angular_coverage(q, a, o, trim=0.02) for q in P]))
    assert angular_coverage(P[:, :0], a.expand(2, 3), o.expand(2, 3), trim=0.02).tolist() == [0.0, 0.0]
    with pytest.raises(ValueError, match="trim"):
        angular_coverage(pts, a, o, trim=0.5)
    # the signed angles behind it: about the mean direction, batched = one by one
    from env3d_torch.primitives.cylinder import arc_angles

    ang = arc_angles(pts[:101], a, o)
    assert ang.shape == (101,) and abs(float(ang.max() - ang.min()) - 2.0) < 1e-9 and abs(float(ang.mean())) < 1e-9
    assert torch.allclose(arc_angles(P, a.expand(2, 3), o.expand(2, 3), m)[1, 40:], arc_angles(pts.flip(0)[40:], a, o))
