"""Differentiable surrogate vs. random sweep for threshold tuning, at equal wall time.

For each scene set (``tune.seed`` = 0, 1, ...: different synthetic scenes for tuning and held-out),
from the deliberately poor ``tune.start`` of ``configs/tune/default.yaml``:

* **surrogate**: :func:`env3d_torch.tuning.tune_surrogate` (soft-threshold score, Adam), its
  checkpoints scored by the real segmenter on the tuning scenes; wall time ``T`` (features +
  optimisation + hard checkpoint scores);
* **random, equal time**: the random search of ``env3d tune`` (trial 0 = start) until ``T`` is used up;
* **random, equal evaluations**: the random search with as many segmentations of the tuning scenes
  as the surrogate used (the start + its checkpoints; the wall time of both is dominated by them, and
  it does not depend on the machine's load);
* **random, 20 trials**: the default sweep (reference; longer);
* the source defaults of ``configs/segmentation/default.yaml`` (reference, no tuning).

Every result is scored with the hard segmenter (Hoover correct rate, T = 0.8) on the tuning and the
held-out scenes. Prints a table and writes ``benchmarks/results/eval_tune_surrogate.json``.

Usage: .venv/bin/python scripts/tune_compare.py [--seeds 0 1 2] [--trials 20] [overrides ...]
(shared CPU: wall times are noisy; both searches run interleaved on the same machine.)
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np
import torch
from omegaconf import OmegaConf

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from env3d_torch.cli import load_config  # noqa: E402
from env3d_torch.tuning.surrogate import tune_surrogate  # noqa: E402
from env3d_torch.tuning.tune import _apply, labelled_scenes, sample_params, score_config, surrogate_features  # noqa: E402


def random_search(cfg, scenes, start, space, seed, *, trials=None, budget_s=None):
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    best, k = None, 0
    while True:
        if trials is not None and k >= trials:
            break
        if budget_s is not None and k > 0 and time.perf_counter() - t0 >= budget_s:
            break
        p = dict(start) if k == 0 else sample_params(space, rng)
        s = score_config(_apply(cfg, p), scenes)[0]
        if best is None or s > best[0]:
            best = (s, p)
        k += 1
    return {"score": best[0], "params": best[1], "trials": k, "seconds": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/eval_tune_surrogate.json"))
    ap.add_argument("overrides", nargs="*")
    A = ap.parse_args()
    torch.set_num_threads(1)
    rows = []
    for seed in A.seeds:
        cfg = load_config(["data=synthetic", f"tune.seed={seed}", *A.overrides])
        t = cfg.tune
        space = OmegaConf.to_container(t.space, resolve=True)
        start = OmegaConf.to_container(t.start, resolve=True)
        so = OmegaConf.to_container(t.surrogate, resolve=True)
        tune_sc, hold = labelled_scenes(cfg, "tune"), labelled_scenes(cfg, "holdout")
        hold_score = lambda p: score_config(_apply(cfg, p), hold)[0]  # noqa: E731
        t0 = time.perf_counter()
        feats = surrogate_features(cfg, tune_sc)
        sur = tune_surrogate(feats, start, space, hard_score=lambda p: score_config(_apply(cfg, p), tune_sc)[0], **so)
        s_start = score_config(_apply(cfg, start), tune_sc)[0]  # (env3d tune scores the start too)
        t_sur = time.perf_counter() - t0
        eq = random_search(cfg, tune_sc, start, space, seed, budget_s=t_sur)
        ev = random_search(cfg, tune_sc, start, space, seed, trials=1 + len(sur["checkpoints"]))
        r20 = random_search(cfg, tune_sc, start, space, seed, trials=A.trials)
        dflt = {k: OmegaConf.select(cfg, k) for k in start}
        row = {
            "seed": seed,
            "start": {"tune": s_start, "holdout": hold_score(start)},
            "defaults": {"tune": score_config(_apply(cfg, dflt), tune_sc)[0], "holdout": hold_score(dflt), "params": dflt},
            "surrogate": {"tune": max(sur["score"], s_start), "holdout": hold_score(sur["params"] if sur["score"] >= s_start else start),
                          "seconds": t_sur, "hard_evals": 1 + len(sur["checkpoints"]), "soft_start": sur["soft_start"],
                          "soft_final": sur["soft_final"], "params": sur["params"]},
            "random_equal_time": {"tune": eq["score"], "holdout": hold_score(eq["params"]), "seconds": eq["seconds"],
                                  "hard_evals": eq["trials"], "params": eq["params"]},
            "random_equal_evals": {"tune": ev["score"], "holdout": hold_score(ev["params"]), "seconds": ev["seconds"],
                                   "hard_evals": ev["trials"], "params": ev["params"]},
            f"random_{A.trials}": {"tune": r20["score"], "holdout": hold_score(r20["params"]), "seconds": r20["seconds"],
                                   "hard_evals": r20["trials"], "params": r20["params"]},
        }
        rows.append(row)
        print(f"seed {seed}: surrogate {row['surrogate']['tune']:.3f}/{row['surrogate']['holdout']:.3f} in {t_sur:.1f} s; "
              f"random (equal time, {eq['trials']} trials) {row['random_equal_time']['tune']:.3f}/{row['random_equal_time']['holdout']:.3f}; "
              f"random {A.trials} {row[f'random_{A.trials}']['tune']:.3f}/{row[f'random_{A.trials}']['holdout']:.3f} in {r20['seconds']:.1f} s",
              flush=True)
    keys = ["start", "defaults", "surrogate", "random_equal_time", "random_equal_evals", f"random_{A.trials}"]
    print(f"\n{'method':22s} {'tune (mean)':>12s} {'held-out (mean)':>16s} {'seconds':>8s} {'hard evals':>11s}")
    summary = {}
    for k in keys:
        tu = float(np.mean([r[k]["tune"] for r in rows]))
        ho = float(np.mean([r[k]["holdout"] for r in rows]))
        sec = float(np.mean([r[k].get("seconds", float("nan")) for r in rows]))
        ev = float(np.mean([r[k].get("hard_evals", 1) for r in rows]))
        summary[k] = {"tune": tu, "holdout": ho, "seconds": sec, "hard_evals": ev}
        print(f"{k:22s} {tu:12.3f} {ho:16.3f} {sec:8.1f} {ev:11.1f}")
    out = {"seeds": A.seeds, "overrides": A.overrides, "rows": rows, "summary": summary,
           "note": "Hoover correct rate (T=0.8); tune/held-out scenes per tune.seed; shared CPU, 1 thread"}
    pathlib.Path(A.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(A.out).write_text(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
