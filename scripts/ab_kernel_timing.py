"""A/B timing of single compiled kernels (or other module-level functions of the segmentation
stages): this checkout's against another checkout's (a ``git
worktree`` of an older commit), each in its own process, on the inputs the kernel receives during
``segment()`` on TUM fr1_rpy frames 0/15/30/45/200 (640x480).

Each process imports its checkout's ``env3d_torch``, wraps the named module-level kernels to keep
a copy of every call's arguments, segments the frames once (which also compiles the kernels), then
calls each kernel again on every captured input (a fresh copy per call, made outside the timed
region; ``--calls`` times, median) and prints the sum of those medians per frame. The processes
run alternately, base first, ``--rounds`` times, so both sides see the machine's drift alike; the
script prints the median over the rounds per side and writes JSON. Only kernels with the same
name and signature on both sides can be compared (the captured inputs are each side's own; with
label-identical code they are the same values).

    ENV3D_DATA=../shared/data .venv/bin/python scripts/ab_kernel_timing.py --base /tmp/wt \\
        --kernels rings._cell_moments_kernel,rings._quadric_test_kernel [--rounds 3] [--calls 9] [--out PATH]

``--kernels``: ``module.name`` pairs, the module under ``env3d_torch.segmentation``.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import textwrap

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]

_WORKER = textwrap.dedent("""
    import importlib, json, sys, time
    import numpy as np
    repo, kernels, frames, calls = sys.argv[1], sys.argv[2].split(","), [int(x) for x in sys.argv[3].split(",")], int(sys.argv[4])
    sys.path.insert(0, repo)
    import env3d_torch as m
    if not m.__file__.startswith(repo):
        raise SystemExit(f"env3d_torch imported from {m.__file__}, not {repo}")
    seq = m.TumSequence(m.data_root() / "tum_fr1_rpy")  # depth / 5000, the fr1 intrinsics (as ab_frames.py)
    rec, orig = {}, {}
    def cp(x):
        return x.copy() if isinstance(x, np.ndarray) else x
    for spec in kernels:
        mod_name, name = spec.split(".")
        mod = importlib.import_module("env3d_torch.segmentation." + mod_name)
        f = getattr(mod, name)
        orig[spec], rec[spec] = f, []
        def spy(*a, _f=f, _r=rec[spec]):
            _r.append([cp(x) for x in a])
            return _f(*a)
        setattr(mod, name, spy)
    for i in frames:
        m.segment(seq[i])
    for spec in kernels:
        mod_name, name = spec.split(".")
        setattr(importlib.import_module("env3d_torch.segmentation." + mod_name), name, orig[spec])
    out = {}
    for spec in kernels:
        f, tot = orig[spec], 0.0
        for a in rec[spec]:
            ts = []
            for _ in range(calls):
                b = [cp(x) for x in a]
                t = time.perf_counter()
                f(*b)
                ts.append(time.perf_counter() - t)
            tot += float(np.median(ts))
        out[spec] = {"calls_per_frame": len(rec[spec]) / len(frames), "ms_per_frame": tot * 1e3 / len(frames)}
    print(json.dumps(out))
""")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, help="the other checkout (a git worktree)")
    ap.add_argument("--kernels", required=True, help="comma-separated module.name of compiled kernels")
    ap.add_argument("--frames", default="0,15,30,45,200")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--calls", type=int, default=9)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "ab_kernel_timing.json"))
    A = ap.parse_args()
    base = pathlib.Path(A.base).resolve()
    res = {"base": [], "now": []}
    for r in range(A.rounds):
        for side, repo in (("base", base), ("now", ROOT)):
            p = subprocess.run([sys.executable, "-c", _WORKER, str(repo), A.kernels, A.frames, str(A.calls)],
                               capture_output=True, text=True, check=True)
            res[side].append(json.loads(p.stdout.strip().splitlines()[-1]))
            print(f"round {r + 1} {side}: " + ", ".join(f"{k} {v['ms_per_frame']:.3f}" for k, v in res[side][-1].items()), flush=True)
    summary = {}
    print(f"{'kernel':40s} {'calls/frame':>11s} {'base ms':>8s} {'now ms':>8s} {'now/base':>8s}")
    for k in A.kernels.split(","):
        b = float(np.median([x[k]["ms_per_frame"] for x in res["base"]]))
        n = float(np.median([x[k]["ms_per_frame"] for x in res["now"]]))
        c = res["now"][0][k]["calls_per_frame"]
        summary[k] = {"calls_per_frame": c, "base_ms_per_frame_median": b, "now_ms_per_frame_median": n, "ratio": n / b if b else None}
        print(f"{k:40s} {c:11.1f} {b:8.3f} {n:8.3f} {n / b if b else float('nan'):8.3f}")

    def rev(p: pathlib.Path) -> str:
        try:
            return subprocess.run(["git", "-C", str(p), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
        except OSError:  # pragma: no cover
            return ""

    pathlib.Path(A.out).write_text(json.dumps({"base": rev(base) or str(base), "now": rev(ROOT), "frames": A.frames,
                                               "rounds": A.rounds, "calls": A.calls, "kernels": summary, "raw": res}, indent=1))
    print(f"wrote {A.out}")


if __name__ == "__main__":
    main()
