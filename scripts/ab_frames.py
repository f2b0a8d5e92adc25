"""Whole-frame A/B timing of ``segment()``: this checkout against another one, in lockstep.

Two worker processes, one per checkout, each import their own ``env3d_torch`` and load the same
frames (TUM fr1_rpy frames 0/15/30/45/200 at 640x480). After a warm-up call per frame, the driver
has them segment the frames alternately, one call at a time (A, B, B, A, ... so neither side always
goes first), and each worker times its own call (wall and CPU of its process). Consecutive calls
see the machine in the same phase, so the per-pair ratio B/A is robust to the shared CPU's drift
(which changes whole-frame times by 2x within minutes); both workers run on one core (``--cpu``),
so neither keeps the other core's load. The script prints the median times per
frame of both sides and the median and quartiles of the per-pair ratios, and writes JSON.

    ENV3D_DATA=../shared/data .venv/bin/python scripts/ab_frames.py --base /tmp/wt [--reps 8] [--set mode=planes] [--cpu 0] [--out PATH]

An A/A run (``--base`` a worktree of the same commit) shows the spread of the method itself.

``--base`` is the "before" checkout (a ``git worktree``); its first run compiles its numba kernels
(about 90 s, outside the timing).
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
    import json, os, sys, time
    repo, frames_s, kw, cpu = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), int(sys.argv[4])
    if cpu >= 0 and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cpu})  # both workers on one core: neither gets the other core's neighbours
    sys.path.insert(0, repo)
    import env3d_torch as m
    if not m.__file__.startswith(repo):
        raise SystemExit(f"env3d_torch imported from {m.__file__}, not {repo}")
    seq = m.TumSequence(m.data_root() / "tum_fr1_rpy")  # depth / 5000, the fr1 intrinsics
    frs = [seq[int(i)] for i in frames_s.split(",")]
    for f in frs:
        m.segment(f, **kw)
    print("ready", flush=True)
    for line in sys.stdin:
        i = int(line)
        t0, c0 = time.perf_counter(), time.process_time()
        out = m.segment(frs[i], **kw)
        t1, c1 = time.perf_counter(), time.process_time()
        print(json.dumps([1e3 * (t1 - t0), 1e3 * (c1 - c0), len(out[0].segments)]), flush=True)
""")


def _start(repo: str, frames: str, kw: dict, cpu: int) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", _WORKER, str(pathlib.Path(repo).resolve()), frames, json.dumps(kw), str(cpu)],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
    line = p.stdout.readline()
    if line.strip() != "ready":
        raise SystemExit(f"worker for {repo} did not start")
    return p


def _call(p: subprocess.Popen, i: int) -> list:
    p.stdin.write(f"{i}\n")
    p.stdin.flush()
    return json.loads(p.stdout.readline())


def main():
    from _overrides import add_set_argument, parse_sets

    ap = argparse.ArgumentParser()
    ap.add_argument("--base", required=True, help="root of the 'before' checkout")
    ap.add_argument("--reps", type=int, default=8)
    ap.add_argument("--frames", default="0,15,30,45,200")
    add_set_argument(ap)
    ap.add_argument("--cpu", type=int, default=0, help="pin both workers to this core (-1: no pinning)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "ab_frames.json"))
    A = ap.parse_args()
    kw = parse_sets(A.set)
    names = A.frames.split(",")
    a = _start(A.base, A.frames, kw, A.cpu)
    b = _start(str(ROOT), A.frames, kw, A.cpu)
    rows = {n: {"base": [], "now": []} for n in names}
    try:
        for r in range(A.reps):
            for i, n in enumerate(names):
                order = (("base", a), ("now", b)) if (r + i) % 2 == 0 else (("now", b), ("base", a))
                for side, p in order:
                    rows[n][side].append(_call(p, i))
    finally:
        for p in (a, b):
            p.stdin.close()
            p.wait(timeout=60)
    res = {"base": str(pathlib.Path(A.base).resolve()), "now": str(ROOT), "overrides": kw, "reps": A.reps, "cpu": A.cpu, "frames": {}}
    print(f"{'frame':8s} {'base ms':>8s} {'now ms':>8s} {'ratio now/base: median':>24s} {'q25':>6s} {'q75':>6s} {'segments':>9s}")
    all_r = []
    for n in names:
        wb = np.array([x[0] for x in rows[n]["base"]])
        wn = np.array([x[0] for x in rows[n]["now"]])
        rat = wn / wb
        all_r.append(rat)
        res["frames"][f"tum{n}"] = {"base_wall_ms": wb.tolist(), "now_wall_ms": wn.tolist(),
                                    "base_cpu_ms": [x[1] for x in rows[n]["base"]], "now_cpu_ms": [x[1] for x in rows[n]["now"]],
                                    "segments": [rows[n]["base"][0][2], rows[n]["now"][0][2]], "ratio_median": float(np.median(rat))}
        print(f"tum{n:5s} {np.median(wb):8.1f} {np.median(wn):8.1f} {np.median(rat):24.3f} {np.quantile(rat, 0.25):6.3f} "
              f"{np.quantile(rat, 0.75):6.3f} {rows[n]['base'][0][2]:4d}/{rows[n]['now'][0][2]:<4d}")
    allr = np.concatenate(all_r)
    res["ratio_median_all"] = float(np.median(allr))
    res["ratio_q25_q75_all"] = [float(np.quantile(allr, 0.25)), float(np.quantile(allr, 0.75))]
    print(f"all pairs: ratio median {np.median(allr):.3f} (q25 {np.quantile(allr, 0.25):.3f}, q75 {np.quantile(allr, 0.75):.3f}), "
          f"{allr.size} pairs")
    pathlib.Path(A.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(A.out).write_text(json.dumps(res, indent=1))
    print("wrote", A.out)


if __name__ == "__main__":
    main()
