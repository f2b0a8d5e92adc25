"""Three numba patterns behind rounds 14 and 16 of ``docs/results_segmentation_speed.md``, timed on the
project's own functions (compiled here without numba's cache, so both variants are fresh):

1. **A per-value helper called, not inlined.** :func:`env3d_torch.segmentation.rings._noise_kernel`
   with its helpers ``_noise_at`` / ``_nu_ramps`` compiled as separate functions (every array
   argument passed as a structure per call) against the helpers compiled into it
   (``inline="always"``, as ``rings.INLINE`` does), on 260k depths and a 4-bin noise model.
2. **A run-time flag tested inside a hot loop.** The planes' noise scatters with the noise model
   evaluated per point inside the accumulation loop (its form chosen by a run-time flag there)
   against :func:`env3d_torch.segmentation.describe._plane_noise_scatters_kernel` (the depths
   gathered first, one call of the noise kernel, then the accumulation), on 60 segments of 200-20k
   points (260k subsampled points). The results are checked equal.
3. **Small shared accumulation helpers called, not inlined.** The cylinder refinement's
   Gauss-Newton loop (:func:`env3d_torch.segmentation.fits_jit._refine_cylinder_kernel`, 6000
   points, 20 steps) with its normal-equation helpers ``_add_normal_equations`` / ``_mirror_upper``
   compiled as separate functions against inlined (as ``rings.INLINE`` does); and the moment sums
   (``rings._bin_moments_kernel``, 300k points, 60 labels) with ``_add_point`` -> ``_add_signed``
   called against inlined. The results are checked equal.

Prints the median of ``--reps`` calls each and writes ``benchmarks/results/numba_patterns.json``.

    .venv/bin/python benchmarks/bench_numba_patterns.py [--reps 20]
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from _timing import ROOT, median_time  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=20)
    A = ap.parse_args()
    import numba
    from env3d_torch.segmentation import describe, rings

    if not rings.available():
        print("numba not importable")
        return
    rng = np.random.default_rng(0)
    zk, nk, sa, s0 = np.array([1.0, 1.6, 2.2, 3.0]), np.array([1.2, 0.9, 1.1, 1.5]), 1.425e-3, 2e-4
    z = rng.random(260000) + 0.8

    # 1. the noise kernel with its helpers called or inlined (fresh compilations of the same source)
    def build(inline: str):
        jit = numba.njit(nogil=True, inline=inline)
        nu_ramps = jit(rings._nu_ramps.py_func)
        g = dict(rings._noise_at.py_func.__globals__, _nu_ramps=nu_ramps)
        noise_at = jit(type(rings._noise_at.py_func)(rings._noise_at.py_func.__code__, g))
        g2 = dict(rings._noise_kernel.py_func.__globals__, _noise_at=noise_at)
        return numba.njit(nogil=True)(type(rings._noise_kernel.py_func)(rings._noise_kernel.py_func.__code__, g2))

    called, inlined = build("never"), build("always")
    ref = rings._noise_kernel(z, zk, nk, sa, s0, True)
    assert np.array_equal(called(z, zk, nk, sa, s0, True), ref) and np.array_equal(inlined(z, zk, nk, sa, s0, True), ref)
    rows = {"noise kernel, helpers called (260k values)": median_time(lambda: called(z, zk, nk, sa, s0, True), A.reps),
            "noise kernel, helpers inlined (260k values)": median_time(lambda: inlined(z, zk, nk, sa, s0, True), A.reps)}

    # 2. the noise model inside the accumulation loop (run-time form flag) against depths first
    noise_at, ramp_slopes = rings._noise_at, rings._ramp_slopes

    @numba.njit(nogil=True)
    def in_loop(X, st, planes, zk, nk, sa, s0):
        P = planes.size
        tot = 0
        for j in range(P):
            a, b = st[planes[j]], st[planes[j] + 1]
            step = max(1, (b - a) // 4096)
            tot += (b - a + step - 1) // step
        large = tot > 4096
        ok, sl = ramp_slopes(zk, nk)
        S = np.zeros((P, 3, 3))
        for j in range(P):
            a, b = st[planes[j]], st[planes[j] + 1]
            step = max(1, (b - a) // 4096)
            c = np.zeros(6)
            n = 0
            for t in range(a, b, step):
                x0, x1, x2 = np.float64(X[0, t]), np.float64(X[1, t]), np.float64(X[2, t])
                zz = x2 if x2 > 1e-6 else 1e-6
                w = noise_at(zz, zk, nk, sa, s0, large, ok, sl) / zz
                q0, q1, q2 = (x0 - 0.0) * w, (x1 - 0.0) * w, (x2 - 0.0) * w
                c[0] += q0 * q0
                c[1] += q0 * q1
                c[2] += q0 * q2
                c[3] += q1 * q1
                c[4] += q1 * q2
                c[5] += q2 * q2
                n += 1
            S[j, 0, 0], S[j, 0, 1], S[j, 0, 2] = c[0] / n, c[1] / n, c[2] / n
            S[j, 1, 0], S[j, 1, 1], S[j, 1, 2] = c[1] / n, c[3] / n, c[4] / n
            S[j, 2, 0], S[j, 2, 1], S[j, 2, 2] = c[2] / n, c[4] / n, c[5] / n
        return S

    sizes = rng.integers(200, 20000, 60)
    st = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    X = (rng.random((3, int(st[-1]))) + [[0.0], [0.0], [0.8]]).astype(np.float32)
    planes = np.arange(60, dtype=np.int64)
    args = (X, st, planes, zk, nk, sa, s0)
    assert np.array_equal(in_loop(*args), describe._plane_noise_scatters_kernel(*args))
    rows["noise scatters, noise model inside the loop (60 planes, 260k points)"] = median_time(lambda: in_loop(*args), A.reps)
    rows["noise scatters, depths first (describe._plane_noise_scatters_kernel)"] = median_time(
        lambda: describe._plane_noise_scatters_kernel(*args), A.reps)
    # 3. small accumulation helpers called or inlined (fresh compilations of the same sources)
    from env3d_torch.segmentation import fits_jit

    def rebuild(fn, inline: str, **helpers):
        """``fn`` compiled afresh with the named helpers compiled with ``inline``."""
        g = dict(fn.py_func.__globals__)
        for name, h in helpers.items():
            g[name] = numba.njit(nogil=True, inline=inline)(h)
        return numba.njit(nogil=True)(type(fn.py_func)(fn.py_func.__code__, g))

    th, hh = rng.uniform(-1.2, 1.2, 6000), rng.uniform(0, 0.5, 6000)
    cyl = np.stack([0.05 * np.sin(th), hh, 1.5 - 0.05 * np.cos(th)], 1) + rng.normal(0, 1e-3, (6000, 3))
    a0 = np.array([0.05, 1.0, 0.02]) / np.linalg.norm([0.05, 1.0, 0.02])
    o0 = np.array([0.01, 0.0, 1.52])
    lab = rng.integers(0, 60, 300000)
    Pm = rng.normal(2.0, 0.5, (3, 300000))
    ne = {"_add_normal_equations": fits_jit._add_normal_equations.py_func, "_mirror_upper": fits_jit._mirror_upper.py_func}
    for inline in ("never", "always"):
        add_signed = numba.njit(nogil=True, inline=inline)(rings._add_signed.py_func)
        add_point = numba.njit(nogil=True, inline=inline)(type(rings._add_point.py_func)(
            rings._add_point.py_func.__code__, dict(rings._add_point.py_func.__globals__, _add_signed=add_signed)))
        refine = rebuild(fits_jit._refine_cylinder_kernel, inline, **ne)
        binm = numba.njit(nogil=True)(type(rings._bin_moments_kernel.py_func)(
            rings._bin_moments_kernel.py_func.__code__, dict(rings._bin_moments_kernel.py_func.__globals__, _add_point=add_point)))
        ra, rb = refine(cyl, a0, o0, 0.045, 20, 1), fits_jit._refine_cylinder_kernel(cyl, a0, o0, 0.045, 20, 1)
        assert all(np.array_equal(x, y) for x, y in zip(ra, rb))
        assert all(np.array_equal(x, y) for x, y in zip(binm(lab, Pm, 60), rings._bin_moments_kernel(lab, Pm, 60)))
        word = "called" if inline == "never" else "inlined"
        rows[f"cylinder refinement, normal-equation helpers {word} (6000 points)"] = median_time(
            lambda: refine(cyl, a0, o0, 0.045, 20, 1), A.reps)
        rows[f"moment sums, accumulation helper {word} (300k points)"] = median_time(lambda: binm(lab, Pm, 60), A.reps)
    print(f"{'variant':72s} {'ms':>7s}")
    for k, v in rows.items():
        print(f"{k:72s} {v * 1e3:7.2f}")
    out = ROOT / "benchmarks" / "results" / "numba_patterns.json"
    out.write_text(json.dumps({"reps": A.reps, "median_ms": {k: v * 1e3 for k, v in rows.items()}}, indent=1))
    print("wrote", out)


if __name__ == "__main__":
    main()
