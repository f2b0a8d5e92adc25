"""The compiled CPU paths of ``segment()`` against the tensor code they replace, call by call
(one torch thread, the median of repeated calls after a warm-up; numba's compile is not timed):

* ``plane_from_moments`` (``fits_jit._planes_fit_kernel``) for 1 / 100 / 1000 regions;
* ``ransac_planes`` (``classify._ransac_planes_np``) on a noisy three-face staircase of 160x120 px;
* the block statistics ``cell_prefix`` with ``compile=False`` (``rings.cell_prefix_numba``) on a
  640x480 frame at blocks of 10 px and on a 710x640 mosaic at 5 px (the re-split's size on TUM);
* the refinement merges on the inputs they get in ``segment()`` of a TUM fr1_rpy frame (or the
  synthetic kitchen without the data): the cell stage's ``merge_cell_regions``
  (``fits_jit._cell_merge_kernel``) and the final ``merge_segments`` (``fits_jit._final_merge_kernel``),
  against their tensor rounds (the per-pair kernels and plane fits compiled in both);
* the reclamation's rings (``rings._rings_kernel``) on the same frame's first reclamation call,
  against the NumPy rings (``grg._rings_np``);
* the description's least-trimmed strip planes (``describe._strip_planes``) on the same frame's
  plane segments: the compiled concentration steps (``fits_jit._strip_steps_kernel``) against the
  NumPy / torch loop;
* the curved stage's free components (``classify._free_components``: the compiled mask,
  statistics and gather) and their planes' inlier test (``classify._add_component_planes``,
  ``rings._component_inliers_kernel``) against the array code, on the same frame's first call;
* the split of a frame's segments into their 4-connected pieces (``connectivity.split_disconnected``:
  OpenCV's components on the doubled grid, the grid and the piece counts compiled against NumPy);
* the numba block statistics against the ``torch.compile`` (inductor) kernel, 640x480 (the compile
  itself not timed; skipped where compiling is off).

Prints a table (ms per call, ratio) and writes ``benchmarks/results/segmentation_kernels.json``.

    .venv/bin/python benchmarks/bench_segmentation_kernels.py [--reps 20]
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
from _timing import median_time  # noqa: E402


def med_ms(f, reps: int) -> float:
    """Median wall ms of ``f()`` (after one warm-up call)."""
    return median_time(f, reps) * 1e3


def surface(H: int, W: int, seed: int = 0):
    """A gently curved, noisy surface at ~1.5 m with 10 % holes: ``P (1,3,H,W)`` float32, ``V``."""
    g = torch.Generator().manual_seed(seed)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    z = 1.5 + 0.3 * torch.sin(u / 50) + 1e-3 * torch.randn(H, W, generator=g)
    P = torch.stack([(u - W / 2) / 500 * z, (v - H / 2) / 500 * z, z])[None]
    return P, torch.rand(1, 1, H, W, generator=g) > 0.1


def _frame():
    """TUM fr1_rpy frame 0 as ``Frames`` (the synthetic kitchen, near view, without the data)."""
    import env3d_torch

    root = env3d_torch.data_root() / "tum_fr1_rpy"
    if (root / "depth.txt").exists():
        from PIL import Image

        lines = [ln.split() for ln in (root / "depth.txt").read_text().splitlines() if ln and not ln.startswith("#")]
        z = np.asarray(Image.open(root / lines[0][1]), np.float32) / 5000.0
        K = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]], np.float32)
        return env3d_torch.Frames.from_depth(z[None], K[None])
    from env3d_torch.data.synthetic import make_preset, render, structured_light_noise

    r = render(make_preset("kitchen", "near", seed=0), H=480, W=640)
    return r.frames(depth=structured_light_noise(r.depth, torch.Generator().manual_seed(0), normals=r.normals, points=r.points))


def _pair(fa, fb, reps: int) -> dict:
    a, b = med_ms(fa, reps), med_ms(fb, reps)
    return {"compiled_ms": a, "tensor_ms": b, "ratio": b / a}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "segmentation_kernels.json"))
    A = ap.parse_args()
    torch.set_num_threads(1)
    from env3d_torch.segmentation import cells, classify, fits_jit, grg, rings

    if not (fits_jit.available() and rings.available()):
        raise SystemExit("numba not importable: nothing to compare")
    rows = {}

    def both(name, f, mods):
        """``f`` with the kernels, then with ``available()`` of ``mods`` returning False."""
        a = med_ms(f, A.reps)
        saved = [(m, m.available) for m in mods]
        for m, _ in saved:
            m.available = lambda: False
        try:
            b = med_ms(f, A.reps)
        finally:
            for m, av in saved:
                m.available = av
        rows[name] = {"compiled_ms": a, "tensor_ms": b, "ratio": b / a}

    rng = np.random.default_rng(0)
    for R in (1, 100, 1000):
        q = rng.normal(size=(R, 50, 3)) * np.array([1.0, 0.5, 0.01]) + np.array([0.2, 0.1, 1.5])
        n = torch.full((R,), 50.0, dtype=torch.float64)
        s1 = torch.from_numpy(q.sum(1))
        s2 = torch.from_numpy(np.einsum("rni,rnj->rij", q, q))
        both(f"plane_from_moments, {R} regions", lambda: grg.plane_from_moments(n, s1, s2), [fits_jit])

    # three noisy faces side by side (the RANSAC equality test's scene)
    H, W, f = 120, 160, 300.0
    g = torch.Generator().manual_seed(3)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    x, y = (u - W / 2) / f, (v - H / 2) / f
    z = torch.zeros(H, W, dtype=torch.float64)
    for k, (nv, dd) in enumerate([((0.0, 0.0, -1.0), 1.2), ((0.3, 0.0, -1.0), 1.35), ((-0.2, 0.25, -1.0), 1.1)]):
        nn = torch.tensor(nv, dtype=torch.float64)
        nn = nn / nn.norm()
        band = (u >= k * W // 3) & (u < (k + 1) * W // 3)
        z = torch.where(band, dd / -(nn[0] * x + nn[1] * y + nn[2]), z)
    z = z * (1 + 1e-3 * torch.randn(H, W, generator=g, dtype=torch.float64))
    Pf = torch.stack([x * z, y * z, z]).reshape(3, -1).float()
    sigf = torch.full((H * W,), 2e-3, dtype=torch.float64)
    idx = torch.arange(H * W)
    prm = grg.GRGParams()
    both("ransac_planes, 3 faces of 160x120 px",
         lambda: classify.ransac_planes(idx, Pf, sigf, H, W, prm, torch.Generator().manual_seed(7)), [fits_jit])

    for (Hh, Ww, c) in ((480, 640, 10), (710, 640, 5)):
        P, V = surface(Hh, Ww)
        both(f"cell_prefix eager, {Hh}x{Ww}, {c} px blocks", lambda: cells.cell_prefix(P, V, c, compile=False), [rings])

    # the numba block statistics against the inductor kernel (compile=True, compiled before timing)
    P, V = surface(480, 640)
    from env3d_torch import _compile

    if _compile.compile_enabled():
        cells.cell_prefix(P, V, 10, compile=True)
        rows["cell_prefix 640x480, numba vs inductor (tensor column)"] = _pair(
            lambda: cells.cell_prefix(P, V, 10, compile=False), lambda: cells.cell_prefix(P, V, 10, compile=True), A.reps)

    # the merges and rings on the inputs segment() gives them on a real frame
    from env3d_torch.segmentation import graph

    fr = _frame()
    got = {}
    from env3d_torch.segmentation import describe, fits_jit

    orig_c, orig_m, orig_r, orig_s = graph.merge_cell_regions, graph.merge_segments, rings.rings_numba, describe._strip_planes
    orig_fc, orig_cp = classify._free_components, classify._add_component_planes

    def snap(x):
        """a copy of an argument as it was at the call (the calls change labels and models in place)"""
        if isinstance(x, torch.Tensor):
            return x.clone()
        if isinstance(x, grg._Models):
            t = grg._Models(x.dev)
            for f_ in grg._MODEL_FIELDS:
                setattr(t, f_, getattr(x, f_).clone())
            return t
        return x

    def cap(name, fn):
        def g(*a, **k):
            if name not in got:
                got[name] = (tuple(snap(x) for x in a), {kk: snap(v) for kk, v in k.items()})
            return fn(*a, **k)
        return g

    graph.merge_cell_regions, graph.merge_segments = cap("cell", orig_c), cap("final", orig_m)
    rings.rings_numba = cap("rings", orig_r)
    describe._strip_planes = cap("strips", orig_s)
    classify._free_components, classify._add_component_planes = cap("free", orig_fc), cap("cplanes", orig_cp)
    try:
        import env3d_torch

        env3d_torch.segment(fr)
    finally:
        graph.merge_cell_regions, graph.merge_segments, rings.rings_numba = orig_c, orig_m, orig_r
        describe._strip_planes = orig_s
        classify._free_components, classify._add_component_planes = orig_fc, orig_cp
    a, k = got["cell"]
    plain = lambda z, nm=a[4]: nm(z)  # noqa: E731  (not a NoiseModel: the tensor rounds)
    rows["merge_cell_regions, a 640x480 frame's blocks"] = _pair(
        lambda: graph.merge_cell_regions(*a, **k), lambda: graph.merge_cell_regions(*a[:4], plain, *a[5:], **k), A.reps)
    a, k = got["final"]
    models = a[1]

    def fresh():
        return snap(models)

    plain = lambda z, nm=a[5]: nm(z)  # noqa: E731
    rows["merge_segments, a 640x480 frame's segments"] = _pair(
        lambda: graph.merge_segments(a[0], fresh(), *a[2:], **k), lambda: graph.merge_segments(a[0], fresh(), *a[2:5], plain, *a[6:], **k), A.reps)
    a, k = got["rings"]
    rows["reclamation rings (first call), a 640x480 frame"] = _pair(
        lambda: rings.rings_numba(a[0].clone(), *a[1:16], None, *a[17:], **k), lambda: grg._rings_np(a[0].clone(), *a[1:16], None, *a[17:], **k), A.reps)
    a, k = got["strips"]

    def array_loop():
        avail = fits_jit.available
        fits_jit.available = lambda: False
        try:
            return orig_s(*a, **k)
        finally:
            fits_jit.available = avail
    rows["strip planes (least trimmed), a 640x480 frame's planes"] = _pair(lambda: orig_s(*a, **k), array_loop, A.reps)
    # the curved stage's free components (mask, labels, statistics, gathered pixels and noise
    # bounds) and their planes' inlier test, on the frame's first curved-stage call
    a, k = got["free"]
    both("curved stage: free components, a 640x480 frame", lambda: classify._free_components(*a, **k), [rings])
    a, k = got["cplanes"]
    both("curved stage: component planes' inliers, a 640x480 frame",
         lambda: classify._add_component_planes(a[0].clone(), snap(a[1]), *a[2:], **k), [rings])

    import env3d_torch

    # the split of segments into their connected pieces, on the frame's labels as they are before it
    from env3d_torch.segmentation import connectivity

    L0 = env3d_torch.segment(fr, connected=False)[0].labels
    mp = torch.full((int(L0.max()) + 1,), 150, dtype=torch.long)
    both("connected pieces (split_disconnected), a 640x480 frame's labels", lambda: connectivity.split_disconnected(L0, mp), [rings])

    # the layer split's decisions (its first round) on the frame's labels as they are before it
    from env3d_torch.segmentation import layers

    orig_d, got_d = layers._decide, {}

    def cap_d(*a, **k):
        got_d.setdefault("a", (tuple(snap(x) for x in a), k))
        return orig_d(*a, **k)

    layers._decide = cap_d
    try:
        env3d_torch.segment(fr)
    finally:
        layers._decide = orig_d
    a, k = got_d["a"]
    both("layer split decisions (first round), a 640x480 frame", lambda: layers._decide(*a, **k), [rings])
    par = layers._PARALLEL
    layers._PARALLEL = False  # the same without the parallel candidate (the cost of that candidate)
    try:
        both("layer split decisions, no parallel candidate", lambda: layers._decide(*a, **k), [rings])
    finally:
        layers._PARALLEL = par

    print(f"{'call':58s} {'compiled ms':>11s} {'tensor ms':>10s} {'ratio':>6s}")
    for k, r in rows.items():
        print(f"{k:58s} {r['compiled_ms']:11.3f} {r['tensor_ms']:10.3f} {r['ratio']:6.1f}")
    pathlib.Path(A.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(A.out).write_text(json.dumps({"reps": A.reps, "rows": rows}, indent=1))
    print("wrote", A.out)


if __name__ == "__main__":
    main()
